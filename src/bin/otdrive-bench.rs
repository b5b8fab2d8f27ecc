//! `otdrive-bench`: frames per second of the whole pipeline on one GPU, from a camera
//! frame and depth (upload, preprocessing, D2NT, the network, reading the map back).

use std::process::ExitCode;
use std::time::Instant;

use otdrive::cli::{self, Args};
use otdrive::gpu::stage_of;
use otdrive::model::frame::Frame;
use otdrive::{Engine, Error, GpuContext, Result};

const USAGE: &str = "usage: otdrive-bench [options]

Times the whole pipeline from a synthetic 1280x720 RGB frame and depth map (D2NT v3):
upload, preprocessing, D2NT, the network and reading the map back.

options:
  --weights W.safetensors   the engine's weight file; default: synthetic weights for
  --config NAME             eva02_b16_512 (default) or tiny, with --seed N
  --frames N                timed frames (default 20; 1 on a CPU adapter)
  --warmup N                untimed frames first (default 3; 0 on a CPU adapter)
  --height H --width W      frame size (default 720 x 1280)
  --json                    print the report as JSON
  --no-profile              skip the per-stage GPU timing run";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "-h" || a == "--help") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}\n\n{USAGE}");
            ExitCode::FAILURE
        }
    }
}

/// Three significant digits, however small (a CPU adapter's FPS is far below 1).
/// One stage of the frame: GPU time (when profiled), dispatches, cooperative ones.
#[derive(Default)]
struct Stage {
    name: String,
    ms: f64,
    dispatches: usize,
    coop: usize,
}

fn sig3(v: f64) -> String {
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

fn run(args: &[String]) -> Result<()> {
    let a = Args::parse(
        args,
        &[
            "weights", "config", "seed", "frames", "warmup", "height", "width",
        ],
        &["json", "no-profile"],
    )?;
    let (weights, source) = cli::weights(&a, "eva02_b16_512")?;
    let c = weights.config.clone().expect("weights carry a config");
    let (h, w) = (a.parsed("height", 720usize)?, a.parsed("width", 1280usize)?);
    if h == 0 || w == 0 {
        return Err(Error::Config(
            "--height and --width must be positive".into(),
        ));
    }
    let ctx = GpuContext::new()?;
    let cpu_adapter = ctx.info.device_type == wgpu::DeviceType::Cpu;
    let short = cpu_adapter && !a.has("frames") && !a.has("warmup");
    let frames = a
        .parsed("frames", if cpu_adapter { 1 } else { 20usize })?
        .max(1);
    let warmup = a.parsed("warmup", if cpu_adapter { 0 } else { 3usize })?;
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
    let profile = !a.has("no-profile") && ctx.has_timestamps();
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
        for (label, ms) in engine.model.plan.run_profiled(&ctx)? {
            if let Some(s) = stages.iter_mut().find(|s| s.name == stage_of(&label)) {
                s.ms += ms;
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
    if a.has("json") {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("JSON serialises")
        );
        return Ok(());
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
    println!(
        "fps: median {} ({:.1} ms), p90 {} ({:.1} ms)",
        sig3(1.0 / median),
        median * 1e3,
        sig3(1.0 / p90),
        p90 * 1e3
    );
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
