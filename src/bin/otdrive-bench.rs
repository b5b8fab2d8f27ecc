//! `otdrive-bench`: frames per second of the whole pipeline on one GPU, from a camera
//! frame and depth (upload, preprocessing, D2NT, the network, reading the map back).

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use otdrive::cli::WeightArgs;
use otdrive::gpu::stage_of;
use otdrive::model::frame::Frame;
use otdrive::model::weights::Weights;
use otdrive::runner::{self, Executor, Runner};
use otdrive::{Engine, Error, Result};

/// Times the whole pipeline from a synthetic RGB frame and depth map (D2NT v3): upload,
/// preprocessing, D2NT, the network and reading the map back.
#[derive(Parser)]
#[command(name = "otdrive-bench", version)]
struct Args {
    /// The engine's weight file; default: synthetic weights for --config, --seed
    #[command(flatten)]
    weights: WeightArgs,
    /// Timed frames [default: 20; 1 on a CPU adapter or the CPU reference]
    #[arg(long, value_name = "N")]
    frames: Option<usize>,
    /// Untimed frames first [default: 3; 0 on a CPU adapter or the CPU reference]
    #[arg(long, value_name = "N")]
    warmup: Option<usize>,
    /// Frame height
    #[arg(long, value_name = "H", default_value_t = 720)]
    height: usize,
    /// Frame width
    #[arg(long, value_name = "W", default_value_t = 1280)]
    width: usize,
    /// Print the report as JSON
    #[arg(long)]
    json: bool,
    /// Skip the per-stage GPU timing run
    #[arg(long)]
    no_profile: bool,
    /// The GPU where one is found, else the CPU reference
    #[arg(long, value_enum, default_value_t = Executor::Auto)]
    backend: Executor,
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// One stage of the frame: GPU time (when profiled), dispatches, cooperative ones.
#[derive(Default)]
struct Stage {
    name: String,
    ms: f64,
    dispatches: usize,
    coop: usize,
}

/// Three significant digits, however small (a CPU adapter's FPS is far below 1).
fn sig3(v: f64) -> String {
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

fn print_json(report: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(report).expect("JSON serialises");
    println!("{text}");
    Ok(())
}

/// The median and p90 frame rates of frame times in seconds.
fn print_fps(median: f64, p90: f64) {
    println!(
        "fps: median {} ({:.1} ms), p90 {} ({:.1} ms)",
        sig3(1.0 / median),
        median * 1e3,
        sig3(1.0 / p90),
        p90 * 1e3
    );
}

/// The `p` quantile of sorted values (nearest rank).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn run(a: &Args) -> Result<()> {
    let (weights, source) = a.weights.load()?;
    let c = weights
        .config
        .clone()
        .expect("loaded weights carry a config");
    let (h, w) = (a.height, a.width);
    if h == 0 || w == 0 {
        return Err(Error::Config(
            "--height and --width must be positive".into(),
        ));
    }
    let Some(ctx) = runner::open(a.backend, &mut |n| eprintln!("note: {n}"))? else {
        return run_cpu(a, &weights, &source);
    };
    let cpu_adapter = ctx.info.device_type == wgpu::DeviceType::Cpu;
    let short = cpu_adapter && a.frames.is_none() && a.warmup.is_none();
    let frames = a.frames.unwrap_or(if cpu_adapter { 1 } else { 20 }).max(1);
    let warmup = a.warmup.unwrap_or(if cpu_adapter { 0 } else { 3 });
    let mut notes = Vec::new();
    if short {
        notes.push(format!(
            "{} is a CPU adapter: a {} frame takes minutes there, so this run times one \
             frame without warm-up (--frames N, --warmup N to change)",
            ctx.info.name, c.name
        ));
    }
    let frame = Frame::synthetic(h, w, 0);

    let t0 = Instant::now();
    let mut engine = Engine::new(&ctx, &weights, &frame)?;
    let build_s = t0.elapsed().as_secs_f64();
    let memory = ctx.bytes_created();
    for _ in 0..warmup {
        engine.run(&frame)?;
    }
    // Host cost of a frame: uploads plus encoding, without waiting on the GPU.
    let mut encode_ms = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        engine.model.plan.encode_only(&ctx)?;
        encode_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    encode_ms.sort_by(f64::total_cmp);
    let profile = !a.no_profile && ctx.has_timestamps();
    if !ctx.has_timestamps() {
        notes.push("the adapter has no timestamp queries: no per-stage GPU times".into());
    }
    // Stages in the order the frame runs them, with their dispatches and how many of
    // those ran on cooperative matrices.
    let mut stages: Vec<Stage> = Vec::new();
    for (label, coop) in engine.model.plan.paths() {
        let name = stage_of(label);
        let i = match stages.iter().position(|s| s.name == name) {
            Some(i) => i,
            None => {
                stages.push(Stage {
                    name: name.to_string(),
                    ..Default::default()
                });
                stages.len() - 1
            }
        };
        stages[i].dispatches += 1;
        stages[i].coop += coop as usize;
    }
    let mut profiled = |engine: &Engine| -> Result<()> {
        engine.model.write_inputs(&ctx)?;
        for (name, ms) in engine.model.plan.run_profiled_stages(&ctx)? {
            if let Some(s) = stages.iter_mut().find(|s| s.name == name) {
                s.ms = ms;
            }
        }
        engine.read()?;
        Ok(())
    };
    let mut frame_s = Vec::new();
    if short && profile {
        // One frame is all a CPU adapter's default run affords: it is the profiled one.
        notes.push("the timed frame ran with a timestamp around every dispatch".into());
        let t = Instant::now();
        profiled(&engine)?;
        frame_s.push(t.elapsed().as_secs_f64());
    } else {
        for _ in 0..frames {
            let t = Instant::now();
            engine.run(&frame)?;
            frame_s.push(t.elapsed().as_secs_f64());
        }
        if profile {
            profiled(&engine)?;
        }
    }
    frame_s.sort_by(f64::total_cmp);
    let median = percentile(&frame_s, 0.5);
    let p90 = percentile(&frame_s, 0.9);
    let gpu_total: f64 = stages.iter().map(|s| s.ms).sum();
    let coop_total: usize = stages.iter().map(|s| s.coop).sum();

    let report = serde_json::json!({
        "config": c.name,
        "weights": source,
        "executor": "gpu",
        "adapter": ctx.info.name,
        "device_type": format!("{:?}", ctx.info.device_type),
        "backend": format!("{:?}", ctx.info.backend),
        "frame": { "height": h, "width": w, "normals": "depth + D2NT v3" },
        "build_s": build_s,
        "dispatches_per_frame": engine.model.plan.dispatches(),
        "coop_dispatches_per_frame": coop_total,
        "gemm_path": ctx.coop_reason,
        "gpu_memory_bytes": memory,
        "warmup_frames": warmup,
        "timed_frames": frames,
        "median_fps": 1.0 / median,
        "p90_fps": 1.0 / p90,
        "median_frame_ms": median * 1e3,
        "p90_frame_ms": p90 * 1e3,
        "host_encode_ms": percentile(&encode_ms, 0.5),
        "stages": stages
            .iter()
            .map(|s| serde_json::json!({
                "stage": s.name,
                "gpu_ms": profile.then_some(s.ms),
                "dispatches": s.dispatches,
                "coop_dispatches": s.coop,
            }))
            .collect::<Vec<_>>(),
        "notes": notes,
    });
    if a.json {
        return print_json(&report);
    }
    println!(
        "otdrive-bench: {} ({source}), frame {w}x{h} with depth (D2NT v3)",
        c.name
    );
    println!(
        "adapter: {} ({:?}, {:?})",
        ctx.info.name, ctx.info.device_type, ctx.info.backend
    );
    for n in &notes {
        println!("note: {n}");
    }
    println!(
        "plan: built in {build_s:.1} s, {} dispatches per frame ({coop_total} on cooperative matrices), {:.1} MiB of GPU memory",
        engine.model.plan.dispatches(),
        memory as f64 / (1 << 20) as f64
    );
    println!("GEMM path: {}", ctx.coop_reason);
    println!("frames: {warmup} warm-up, {frames} timed (upload + GPU + reading the map back)");
    print_fps(median, p90);
    println!(
        "host encode per frame: {:.2} ms (recording the commands; uploads are in the frame time)",
        percentile(&encode_ms, 0.5)
    );
    if profile {
        println!("GPU ms per stage (timestamp queries, one frame; each dispatch in its own pass):");
    } else {
        println!("dispatches per stage:");
    }
    println!(
        "  {:<14} {:>10}  {:>6}  {:>10}  {:>5}",
        "stage", "ms", "share", "dispatches", "coop"
    );
    for s in &stages {
        let name = if s.name.is_empty() {
            "(other)"
        } else {
            &s.name
        };
        let (ms, share) = match profile {
            true => (
                format!("{:.2}", s.ms),
                format!("{:.1}%", 100.0 * s.ms / gpu_total),
            ),
            false => ("-".into(), "-".into()),
        };
        println!(
            "  {name:<14} {ms:>10}  {share:>6}  {:>10}  {:>5}",
            s.dispatches, s.coop
        );
    }
    if profile {
        println!("  {:<14} {gpu_total:>10.2}", "total");
    }
    Ok(())
}

/// The CPU reference's frame rate: `--backend cpu`, or `auto` without a GPU.
fn run_cpu(a: &Args, weights: &Weights, source: &str) -> Result<()> {
    let c = weights
        .config
        .clone()
        .expect("loaded weights carry a config");
    let frame = Frame::synthetic(a.height, a.width, 0);
    let (frames, warmup) = (a.frames.unwrap_or(1).max(1), a.warmup.unwrap_or(0));
    let mut r = Runner::new(weights, None);
    for _ in 0..warmup {
        r.run(&frame, false)?;
    }
    let mut frame_s = Vec::new();
    for _ in 0..frames {
        let t = Instant::now();
        r.run(&frame, false)?;
        frame_s.push(t.elapsed().as_secs_f64());
    }
    frame_s.sort_by(f64::total_cmp);
    let (median, p90) = (percentile(&frame_s, 0.5), percentile(&frame_s, 0.9));
    if a.json {
        let report = serde_json::json!({
            "config": c.name,
            "weights": source,
            "executor": "cpu",
            "adapter": r.executor(),
            "frame": { "height": a.height, "width": a.width, "normals": "depth + D2NT v3" },
            "warmup_frames": warmup,
            "timed_frames": frames,
            "median_fps": 1.0 / median,
            "p90_fps": 1.0 / p90,
            "median_frame_ms": median * 1e3,
            "p90_frame_ms": p90 * 1e3,
        });
        return print_json(&report);
    }
    println!(
        "otdrive-bench: {} ({source}), frame {}x{} with depth (D2NT v3)",
        c.name, a.width, a.height
    );
    println!("executor: {}", r.executor());
    println!("frames: {warmup} warm-up, {frames} timed (the whole frame on the host, f32)");
    print_fps(median, p90);
    Ok(())
}
