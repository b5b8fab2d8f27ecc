//! GPU timestamps around each dispatch of a plan, for profiling and benchmarks.

use super::context::GpuContext;
use super::plan::Step;
use crate::error::{Error, Result};

/// Query set and buffers for timing a plan's dispatches; made once at plan build.
pub(crate) struct Timer {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    capacity: usize,
}

/// wgpu's cap on queries in one set.
const MAX_QUERIES: usize = 4096;

impl Timer {
    pub fn new(ctx: &GpuContext, steps: usize) -> Self {
        let count = (2 * steps).clamp(2, MAX_QUERIES);
        let bytes = (count * 8) as u64;
        Timer {
            queries: ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: count as u32,
            }),
            resolve: ctx.create_buffer(
                "timestamp resolve",
                bytes,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            readback: ctx.create_buffer(
                "timestamp readback",
                bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            capacity: count / 2,
        }
    }

    /// Runs `steps`, each in its own timed pass, and returns milliseconds per step.
    pub fn run(&self, ctx: &GpuContext, steps: &[Step]) -> Result<Vec<f64>> {
        if steps.len() > self.capacity {
            return Err(Error::Plan(format!(
                "profiling {} dispatches, but one query set holds {}",
                steps.len(),
                self.capacity
            )));
        }
        let n = (2 * steps.len()) as u32;
        ctx.checked("profiling the plan", || {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            for (i, s) in steps.iter().enumerate() {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(&s.label),
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: &self.queries,
                        beginning_of_pass_write_index: Some(2 * i as u32),
                        end_of_pass_write_index: Some(2 * i as u32 + 1),
                    }),
                });
                s.encode(&mut pass);
            }
            enc.resolve_query_set(&self.queries, 0..n, &self.resolve, 0);
            enc.copy_buffer_to_buffer(&self.resolve, 0, &self.readback, 0, n as u64 * 8);
            ctx.queue.submit([enc.finish()]);
        })?;
        let (tx, rx) = std::sync::mpsc::channel();
        self.readback
            .map_async(wgpu::MapMode::Read, ..n as u64 * 8, move |r| {
                // The receiver waits below; a send error means it is gone.
                let _ = tx.send(r);
            });
        ctx.wait()?;
        rx.recv()
            .map_err(|_| Error::Gpu("timestamps: map callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("timestamps: {e}")))?;
        let period_ns = ctx.queue.get_timestamp_period() as f64;
        let ms = {
            let view = self
                .readback
                .get_mapped_range(..n as u64 * 8)
                .map_err(|e| Error::Gpu(format!("timestamps: {e}")))?;
            let ticks: &[u64] = bytemuck::cast_slice(&view);
            ticks
                .chunks_exact(2)
                .map(|t| t[1].saturating_sub(t[0]) as f64 * period_ns / 1e6)
                .collect()
        };
        self.readback.unmap();
        Ok(ms)
    }
}

/// Where a time came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Clock {
    /// GPU timestamp queries around each dispatch, summed.
    Timestamps,
    /// Host wall clock from submit to completion.
    Wall,
}

/// Median time of one run of a plan.
#[derive(Clone, Copy, Debug)]
pub struct Measurement {
    pub median_ms: f64,
    pub clock: Clock,
}

/// Runs `plan` `warmup` times untimed, then `iters` times, and returns the median. Uses
/// timestamps where the adapter has them, else the wall clock around submit and wait.
pub fn measure(
    ctx: &GpuContext,
    plan: &super::Plan,
    warmup: usize,
    iters: usize,
) -> Result<Measurement> {
    for _ in 0..warmup {
        plan.run(ctx)?;
    }
    ctx.wait()?;
    let mut times = Vec::with_capacity(iters.max(1));
    let clock = if ctx.has_timestamps() {
        Clock::Timestamps
    } else {
        Clock::Wall
    };
    for _ in 0..iters.max(1) {
        let ms = match clock {
            Clock::Timestamps => plan.run_profiled(ctx)?.iter().map(|(_, ms)| ms).sum(),
            Clock::Wall => {
                let t = std::time::Instant::now();
                plan.run(ctx)?;
                ctx.wait()?;
                t.elapsed().as_secs_f64() * 1e3
            }
        };
        times.push(ms);
    }
    times.sort_by(f64::total_cmp);
    Ok(Measurement {
        median_ms: times[times.len() / 2],
        clock,
    })
}
