//! Host cost of one dispatch by what it binds (issue 12, item 6): 400 dispatches of a
//! one-invocation kernel that writes one buffer and reads `k` others, encoded into one
//! compute pass, finished and dropped as `Plan::encode_only` does, microseconds a
//! dispatch (median and p10 of the encodes). The read buffers differ from dispatch to
//! dispatch (as a network's weights do), come back every dispatch, or are 256-byte
//! ranges of one buffer. The written buffer alternates between two, so every dispatch
//! needs a barrier, as a chain of kernels does.
//!
//!     cargo bench --bench encode                    # 201 encodes per case
//!     cargo bench --bench encode -- --encodes 1001
//!
//! Nothing runs on the GPU: this is the driver's and wgpu's recording cost alone.

use std::num::NonZeroU64;
use std::time::Instant;

use otdrive::gpu::GpuContext;

#[path = "shared/adapter.rs"]
mod adapter;

const DISPATCHES: usize = 400;
const READS: [usize; 4] = [0, 4, 8, 12];
/// Bytes of each buffer and range; 256 is every adapter's largest offset alignment.
const BYTES: u64 = 256;

/// Where a dispatch's read bindings point.
#[derive(Clone, Copy)]
enum Reads {
    Distinct,
    Same,
    Ranges,
}

fn buffer(ctx: &GpuContext, size: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("bench.encode"),
        size,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    })
}

/// The kernel: `o[0] = 1 + r1[1] + ... + rk[1]`.
fn pipeline(ctx: &GpuContext, reads: usize) -> wgpu::ComputePipeline {
    let mut src = String::from("@group(0) @binding(0) var<storage, read_write> o: array<f32>;\n");
    let mut sum = String::from("1.0");
    for i in 1..=reads {
        src += &format!("@group(0) @binding({i}) var<storage, read> r{i}: array<f32>;\n");
        sum += &format!(" + r{i}[1]");
    }
    src += &format!("@compute @workgroup_size(1) fn main() {{ o[0] = {sum}; }}\n");
    let module = ctx
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("bench.encode"),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
    ctx.device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("bench.encode"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
}

/// One bind group per dispatch.
fn bind_groups(
    ctx: &GpuContext,
    pipe: &wgpu::ComputePipeline,
    k: usize,
    how: Reads,
) -> Vec<wgpu::BindGroup> {
    let layout = pipe.get_bind_group_layout(0);
    let outs = [buffer(ctx, BYTES), buffer(ctx, BYTES)];
    let count = match how {
        Reads::Distinct => DISPATCHES * k,
        Reads::Same => k,
        Reads::Ranges => 0,
    };
    let own: Vec<wgpu::Buffer> = (0..count).map(|_| buffer(ctx, BYTES)).collect();
    let one = buffer(ctx, BYTES * (DISPATCHES * k).max(1) as u64);
    (0..DISPATCHES)
        .map(|d| {
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: outs[d % 2].as_entire_binding(),
            }];
            for j in 0..k {
                let resource = match how {
                    Reads::Distinct => own[d * k + j].as_entire_binding(),
                    Reads::Same => own[j].as_entire_binding(),
                    Reads::Ranges => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &one,
                        offset: BYTES * (d * k + j) as u64,
                        size: NonZeroU64::new(BYTES),
                    }),
                };
                entries.push(wgpu::BindGroupEntry {
                    binding: j as u32 + 1,
                    resource,
                });
            }
            ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("bench.encode"),
                layout: &layout,
                entries: &entries,
            })
        })
        .collect()
}

/// Median and p10 of `encodes` encodes, microseconds a dispatch.
fn time(
    ctx: &GpuContext,
    pipe: &wgpu::ComputePipeline,
    groups: &[wgpu::BindGroup],
    encodes: usize,
) -> (f64, f64) {
    let mut us: Vec<f64> = (0..encodes)
        .map(|_| {
            let t = Instant::now();
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for g in groups {
                    pass.set_pipeline(pipe);
                    pass.set_bind_group(0, g, &[]);
                    pass.dispatch_workgroups(1, 1, 1);
                }
            }
            drop(enc.finish());
            t.elapsed().as_secs_f64() * 1e6 / groups.len() as f64
        })
        .collect();
    us.sort_by(f64::total_cmp);
    (us[us.len() / 2], us[us.len() / 10])
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let encodes = args
        .iter()
        .position(|a| a == "--encodes")
        .and_then(|i| args.get(i + 1)?.parse().ok())
        .unwrap_or(201usize)
        .max(1);
    let ctx = adapter::open();
    println!("{DISPATCHES} dispatches an encode, {encodes} encodes; us a dispatch, median (p10)\n");
    println!(
        "{:<12} {:>16} {:>16} {:>20}",
        "reads", "distinct buffers", "same buffers", "ranges of one buffer"
    );
    let most = ctx.limits.max_storage_buffers_per_shader_stage as usize;
    for k in READS {
        if k + 1 > most {
            println!("1 + {k}: over the adapter's {most} storage buffers per stage");
            continue;
        }
        let pipe = pipeline(&ctx, k);
        let row: Vec<String> = [Reads::Distinct, Reads::Same, Reads::Ranges]
            .into_iter()
            .map(|how| {
                let (median, p10) = time(&ctx, &pipe, &bind_groups(&ctx, &pipe, k, how), encodes);
                format!("{median:.2} ({p10:.2})")
            })
            .collect();
        println!(
            "{:<12} {:>16} {:>16} {:>20}",
            format!("1 + {k}"),
            row[0],
            row[1],
            row[2]
        );
    }
}
