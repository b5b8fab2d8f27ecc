//! Kernel micro-benchmark: GFLOPS (and GB/s where memory-bound) per kernel and shape on
//! the current adapter, with every GEMM core it has (plain, tiled, cooperative) side by
//! side in one run at the network's largest GEMM shapes.
//!
//!     cargo bench --bench kernels                 # every case
//!     cargo bench --bench kernels -- matmul       # cases whose name contains "matmul"
//!     cargo bench --bench kernels -- "cold tiled" # a GEMM case on one core
//!     cargo bench --bench kernels -- --iters 10   # more timed runs per case (default 3)
//!     cargo bench --bench kernels -- --skip plain # not the cases whose name has "plain"
//!                                                 # (the plain GEMM core: most of the time);
//!                                                 # --skip may be given more than once
//!
//! The best GEMM rate printed last is this adapter's roofline for the model's figures;
//! the memory-bound kernels' GB/s are also given as a share of the copy kernel's
//! (`layout::copy_of`, run first in every invocation), and the adapter's own buffer
//! copy is printed above them.

#[path = "shared/adapter.rs"]
mod adapter;
#[path = "kernels/cases.rs"]
mod cases;
#[path = "kernels/gemm_cases.rs"]
mod gemm_cases;
#[path = "kernels/inputs.rs"]
mod inputs;

use cases::cases;
use gemm_cases::gemm_cases;
use otdrive::gpu::timing::{measure, Clock};
use otdrive::gpu::{GpuContext, PlanBuilder};
use otdrive::ops::gemm::Variant;
use otdrive::testing::Rng;

/// The adapter's own copy rate, GB/s (bytes read plus written): `copy_buffer_to_buffer`
/// of 50 MB, the median of `iters` wall-clock runs from submit to completion.
fn buffer_copy_gbs(ctx: &GpuContext, iters: usize) -> f64 {
    let bytes = 2 * 12300 * 1024 * 2; // the copy case's f16 [12300, 1024]
    let buffer = |usage| {
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bench.copy"),
            size: bytes,
            usage,
            mapped_at_creation: false,
        })
    };
    let src = buffer(wgpu::BufferUsages::COPY_SRC);
    let dst = buffer(wgpu::BufferUsages::COPY_DST);
    let mut times = Vec::new();
    for i in 0..=iters {
        let t = std::time::Instant::now();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&src, 0, &dst, 0, bytes);
        ctx.queue.submit([enc.finish()]);
        ctx.wait().unwrap();
        if i > 0 {
            times.push(t.elapsed().as_secs_f64()); // the first is a warm-up
        }
    }
    times.sort_by(f64::total_cmp);
    2.0 * bytes as f64 / times[times.len() / 2] / 1e9
}

/// Whether a case runs: its name has the filter (if any) and none of the skipped parts.
fn wanted(name: &str, filter: &Option<String>, skip: &[String]) -> bool {
    filter.as_ref().is_none_or(|f| name.contains(f.as_str()))
        && !skip.iter().any(|s| name.contains(s.as_str()))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut iters = 3;
    let mut filter: Option<String> = None;
    let mut skip: Vec<String> = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--iters" => iters = it.next().and_then(|v| v.parse().ok()).unwrap_or(iters),
            "--bench" => {} // cargo bench passes this
            "--skip" => skip.extend(it.next().cloned()),
            other => filter = Some(other.to_string()),
        }
    }
    let ctx = adapter::open();
    println!("timed runs per case: {iters} (median)\n");
    println!(
        "{:<20} {:<26} {:>11} {:>9} {:>9} {:>8}",
        "kernel", "shape", "ms", "GFLOPS", "GB/s", "of copy"
    );
    let mut rng = Rng::new(1);
    let mut best: Option<(f64, String)> = None;
    let mut clock = Clock::Wall;
    let mut cores = vec![Variant::Plain, Variant::Tiled];
    if Variant::tiled(&ctx) != Variant::Tiled {
        cores.push(Variant::tiled(&ctx));
    }
    cores.extend(ctx.coop.map(Variant::Coop));
    for c in gemm_cases() {
        for &v in &cores {
            // The filter matches the name with the core, as "matmul cold tiled".
            let name = format!("{} {}", c.name, v.name());
            if !wanted(&name, &filter, &skip) {
                continue;
            }
            let mut pb = PlanBuilder::new(&ctx);
            let out = (c.build)(&mut pb, &mut rng, v);
            pb.keep(out);
            let plan = pb.finish().unwrap_or_else(|e| panic!("{}: {e}", c.name));
            let m = measure(&ctx, &plan, 1, iters).unwrap_or_else(|e| panic!("{}: {e}", c.name));
            clock = m.clock;
            let g = c.flops / (m.median_ms / 1e3) / 1e9;
            println!(
                "{name:<20} {:<26} {:>11.3} {g:>9.2} {:>9}",
                c.shape, m.median_ms, "-"
            );
            if best.as_ref().is_none_or(|(b, _)| g > *b) {
                best = Some((g, format!("{name} {}", c.shape)));
            }
        }
    }
    let adapter_copy = buffer_copy_gbs(&ctx, iters);
    println!(
        "{:<20} {:<26} {:>11} {:>9} {adapter_copy:>9.2} {:>8}",
        "copy_buffer_to_buffer", "50 MB", "-", "-", "-"
    );
    let mut copy_gbs: Option<f64> = None;
    // The broadcast kernels need subgroups exactly 8 wide (as the tiled-bcast GEMM core).
    let bcast = Variant::tiled(&ctx) == Variant::TiledBroadcast;
    for c in cases()
        .iter()
        .filter(|c| c.name == "copy" || wanted(c.name, &filter, &skip))
        .filter(|c| bcast || !c.name.contains("bcast"))
    {
        let mut pb = PlanBuilder::new(&ctx);
        let out = (c.build)(&mut pb, &mut rng);
        pb.keep(out);
        let plan = pb.finish().unwrap_or_else(|e| panic!("{}: {e}", c.name));
        let m = measure(&ctx, &plan, 1, iters).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        clock = m.clock;
        let s = m.median_ms / 1e3;
        let gflops = (c.flops > 0.0).then(|| c.flops / s / 1e9);
        let gbs = (c.bytes > 0.0).then(|| c.bytes / s / 1e9);
        if c.name == "copy" {
            copy_gbs = gbs;
        }
        let of_copy = gbs.zip(copy_gbs).map(|(g, c)| g / c);
        let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        println!(
            "{:<20} {:<26} {:>11.3} {:>9} {:>9} {:>8}",
            c.name,
            c.shape,
            m.median_ms,
            show(gflops),
            show(gbs),
            show(of_copy)
        );
    }
    println!("\nclock: {clock:?}");
    if let Some((g, what)) = best {
        println!("best GEMM: {g:.2} GFLOPS ({what})");
    }
}
