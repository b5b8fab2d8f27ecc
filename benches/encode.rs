//! Host cost of one dispatch by what it binds (issue 12, item 6): 400 dispatches of a
//! one-invocation kernel that writes one buffer and reads `k` others, encoded into one
//! compute pass, finished and dropped as `Plan::encode_only` does, microseconds a
//! dispatch (median and p10 of the encodes). The read buffers differ from dispatch to
//! dispatch (as a network's weights do), come back every dispatch, are 256-byte ranges
//! of one buffer, or are what the dispatches before wrote (a chain, as a network's
//! activations are: each read then needs a barrier as well). Outside a chain the written
//! buffer alternates between two, so every dispatch needs one barrier at least. A last
//! table runs the chain with 4 reads through 1 or 16 pipelines in turn, as a plan's
//! dispatches each run a kernel of their own.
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
    /// The outputs of the `k` dispatches before, in a ring of `k + 2` buffers that
    /// every dispatch writes one of.
    Chain,
}

fn buffer(ctx: &GpuContext, size: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("bench.encode"),
        size,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    })
}

/// The layout every kernel of `reads` read bindings shares: binding 0 written, 1 to
/// `reads` read.
fn layout(ctx: &GpuContext, reads: usize) -> wgpu::BindGroupLayout {
    let entries: Vec<wgpu::BindGroupLayoutEntry> = (0..=reads)
        .map(|i| wgpu::BindGroupLayoutEntry {
            binding: i as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: i > 0 },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect();
    ctx.device
        .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("bench.encode"),
            entries: &entries,
        })
}

/// Kernel `n` of `bgl`'s layout: `o[0] = n + r1[1] + ... + rk[1]` (`n` makes each a
/// pipeline of its own).
fn pipeline(
    ctx: &GpuContext,
    bgl: &wgpu::BindGroupLayout,
    reads: usize,
    n: usize,
) -> wgpu::ComputePipeline {
    let mut src = String::from("@group(0) @binding(0) var<storage, read_write> o: array<f32>;\n");
    let mut sum = format!("{n}.0");
    for i in 1..=reads {
        src += &format!("@group(0) @binding({i}) var<storage, read> r{i}: array<f32>;\n");
        sum += &format!(" + r{i}[1]");
    }
    src += &format!("@compute @workgroup_size(1) fn main() {{ o[0] = {sum}; }}\n");
    let layout = ctx
        .device
        .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("bench.encode"),
            bind_group_layouts: &[Some(bgl)],
            immediate_size: 0,
        });
    let module = ctx
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("bench.encode"),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        });
    ctx.device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("bench.encode"),
            layout: Some(&layout),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        })
}

/// One bind group per dispatch.
fn bind_groups(
    ctx: &GpuContext,
    layout: &wgpu::BindGroupLayout,
    k: usize,
    how: Reads,
) -> Vec<wgpu::BindGroup> {
    let outs = [buffer(ctx, BYTES), buffer(ctx, BYTES)];
    let ring = k + 2;
    let count = match how {
        Reads::Distinct => DISPATCHES * k,
        Reads::Same => k,
        Reads::Ranges => 0,
        Reads::Chain => ring,
    };
    let own: Vec<wgpu::Buffer> = (0..count).map(|_| buffer(ctx, BYTES)).collect();
    let one = buffer(ctx, BYTES * (DISPATCHES * k).max(1) as u64);
    (0..DISPATCHES)
        .map(|d| {
            let written = match how {
                Reads::Chain => &own[d % ring],
                _ => &outs[d % 2],
            };
            let mut entries = vec![wgpu::BindGroupEntry {
                binding: 0,
                resource: written.as_entire_binding(),
            }];
            for j in 0..k {
                let resource = match how {
                    Reads::Distinct => own[d * k + j].as_entire_binding(),
                    Reads::Same => own[j].as_entire_binding(),
                    // Written 1 + j dispatches before (never this one's own, as j < k).
                    Reads::Chain => own[(d + ring - 1 - j) % ring].as_entire_binding(),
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
                layout,
                entries: &entries,
            })
        })
        .collect()
}

/// Median and p10 of `encodes` encodes, microseconds a dispatch; dispatch `d` runs
/// `pipes[d % pipes.len()]`.
fn time(
    ctx: &GpuContext,
    pipes: &[wgpu::ComputePipeline],
    groups: &[wgpu::BindGroup],
    encodes: usize,
) -> (f64, f64) {
    let mut us: Vec<f64> = (0..encodes)
        .map(|_| {
            let t = Instant::now();
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for (g, pipe) in groups.iter().zip(pipes.iter().cycle()) {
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
        "{:<12} {:>16} {:>16} {:>20} {:>16}",
        "reads", "distinct buffers", "same buffers", "ranges of one buffer", "chained"
    );
    let most = ctx.limits.max_storage_buffers_per_shader_stage as usize;
    for k in READS {
        if k + 1 > most {
            println!("1 + {k}: over the adapter's {most} storage buffers per stage");
            continue;
        }
        let bgl = layout(&ctx, k);
        let pipe = [pipeline(&ctx, &bgl, k, 1)];
        let row: Vec<String> = [Reads::Distinct, Reads::Same, Reads::Ranges, Reads::Chain]
            .into_iter()
            .map(|how| {
                let groups = bind_groups(&ctx, &bgl, k, how);
                let (median, p10) = time(&ctx, &pipe, &groups, encodes);
                format!("{median:.2} ({p10:.2})")
            })
            .collect();
        println!(
            "{:<12} {:>16} {:>16} {:>20} {:>16}",
            format!("1 + {k}"),
            row[0],
            row[1],
            row[2],
            row[3]
        );
    }
    let k = 4;
    if k < most {
        println!("\n1 + {k} reads, chained, through several pipelines in turn");
        let bgl = layout(&ctx, k);
        let groups = bind_groups(&ctx, &bgl, k, Reads::Chain);
        for n in [1, 16] {
            let pipes: Vec<_> = (0..n).map(|i| pipeline(&ctx, &bgl, k, i)).collect();
            let (median, p10) = time(&ctx, &pipes, &groups, encodes);
            println!("{n:>3} pipelines {median:>10.2} ({p10:.2})");
        }
    }
}
