//! `otdrive-bench`: frames per second of the whole pipeline on one GPU, from a camera
//! frame and depth (upload, preprocessing, D2NT, the network, reading the map back).

use std::process::ExitCode;
use std::time::Instant;

use clap::Parser;
use otdrive::cli::WeightArgs;
use otdrive::gpu::{op_of, stage_of, Plan};
use otdrive::model::frame::Frame;
use otdrive::model::weights::Weights;
use otdrive::ops::probe;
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
    /// Also time the frames with two in flight (Engine::submit / wait), against the
    /// same count one at a time
    #[arg(long)]
    pipelined: bool,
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

/// Dispatches of a frame grouped by stage or by op kind: GPU time (when profiled),
/// dispatches, cooperative ones, and the FLOPs of the matrix products, convolutions and
/// attention among them.
#[derive(Default)]
struct Group {
    name: String,
    ms: f64,
    dispatches: usize,
    coop: usize,
    flops: u64,
}

/// What a table groups a dispatch under, from its label and FLOPs; `None` leaves it
/// out of that table.
type Key = fn(&str, u64) -> Option<String>;

/// A dispatch's stage.
fn by_stage(label: &str, _: u64) -> Option<String> {
    Some(stage_of(label).to_string())
}

/// A dispatch's op kind.
fn by_op(label: &str, _: u64) -> Option<String> {
    Some(op_of(label).to_string())
}

/// A counted dispatch's op and work, which tells GEMM shapes apart (`matmul 3220
/// MFLOP`); other dispatches are left out (`None`).
fn by_work(label: &str, flops: u64) -> Option<String> {
    (flops > 0).then(|| format!("{} {} MFLOP", op_of(label), sig3(flops as f64 / 1e6)))
}

/// `plan`'s dispatches grouped by `key` of their labels and FLOPs, in the order each
/// group first runs; a dispatch whose key is `None` is left out.
fn group(plan: &Plan, key: Key) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    for ((label, coop), (_, flops)) in plan.paths().zip(plan.dispatch_flops()) {
        let Some(name) = key(label, flops) else {
            continue;
        };
        let i = match groups.iter().position(|g| g.name == name) {
            Some(i) => i,
            None => {
                groups.push(Group {
                    name,
                    ..Default::default()
                });
                groups.len() - 1
            }
        };
        groups[i].dispatches += 1;
        groups[i].coop += coop as usize;
        groups[i].flops += flops;
    }
    groups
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
    // Cold start: loading (or making) the weights, then building the plan.
    let t_load = Instant::now();
    let (weights, source) = a.weights.load()?;
    let load_s = t_load.elapsed().as_secs_f64();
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
    // Host cost of a frame's encode: recording every dispatch into a command buffer and
    // freeing it, without waiting on the GPU. The median of ENCODES: of 5, it moved by
    // half between runs of one build on lavapipe (0.41 to 0.61 ms), where 300 did not.
    const ENCODES: usize = 101;
    let mut encode_ms = Vec::with_capacity(ENCODES);
    for _ in 0..ENCODES {
        let t = Instant::now();
        engine.model.plan.encode_only(&ctx)?;
        encode_ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    encode_ms.sort_by(f64::total_cmp);
    let profile = !a.no_profile && ctx.has_timestamps();
    if !ctx.has_timestamps() {
        notes.push("the adapter has no timestamp queries: no per-stage GPU times".into());
    }
    // Stages and op kinds in the order the frame first runs them, with their dispatches,
    // how many of those ran on cooperative matrices, and their FLOPs.
    let keys: [Key; 3] = [by_stage, by_op, by_work];
    let mut tables = keys.map(|k| (k, group(&engine.model.plan, k)));
    let mut profiled = |engine: &mut Engine| -> Result<()> {
        engine.model.write_inputs(&ctx)?;
        let times = engine.model.plan.run_profiled(&ctx)?;
        let flops = engine.model.plan.dispatch_flops().map(|(_, f)| f);
        for ((label, ms), f) in times.iter().zip(flops) {
            for (key, groups) in tables.iter_mut() {
                let Some(name) = key(label, f) else { continue };
                if let Some(g) = groups.iter_mut().find(|g| g.name == name) {
                    g.ms += ms;
                }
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
        profiled(&mut engine)?;
        frame_s.push(t.elapsed().as_secs_f64());
    } else {
        for _ in 0..frames {
            let t = Instant::now();
            engine.run(&frame)?;
            frame_s.push(t.elapsed().as_secs_f64());
        }
        if profile {
            profiled(&mut engine)?;
        }
    }
    let [stages, ops, works] = tables.map(|(_, groups)| groups);
    // The same count of frames one at a time and two in flight, each timed whole.
    let pipelined = match a.pipelined {
        true => Some((
            frame_s.iter().sum::<f64>(),
            pipelined_s(&mut engine, &frame, frames)?,
        )),
        false => None,
    };
    frame_s.sort_by(f64::total_cmp);
    let median = percentile(&frame_s, 0.5);
    let p90 = percentile(&frame_s, 0.9);
    let coop_total: usize = stages.iter().map(|s| s.coop).sum();
    let dispatches = engine.model.plan.dispatches();
    let encode_median_ms = percentile(&encode_ms, 0.5);
    let encode_us_per_dispatch = 1e3 * encode_median_ms / dispatches as f64;
    // The frame's effective rate against the adapter's GEMM rate on the same path,
    // measured now, in this run.
    let flops = engine.model.plan.flops();
    let frame_gflops = flops as f64 / median / 1e9;
    let gemm = probe::gemm(&ctx, 3)?;

    let report = serde_json::json!({
        "config": c.name,
        "weights": source,
        "executor": "gpu",
        "adapter": ctx.info.name,
        "device_type": format!("{:?}", ctx.info.device_type),
        "backend": format!("{:?}", ctx.info.backend),
        "frame": { "height": h, "width": w, "normals": "depth + D2NT v3" },
        "weights_load_s": load_s,
        "build_s": build_s,
        "dispatches_per_frame": dispatches,
        "gflop_per_frame": flops as f64 / 1e9,
        "effective_gflops": frame_gflops,
        "gemm_probe": {
            "shape": format!("{}x{} @ {}x{}", probe::SHAPE.0, probe::SHAPE.1, probe::SHAPE.1, probe::SHAPE.2),
            "path": gemm.path,
            "gflops": gemm.gflops,
            "clock": format!("{:?}", gemm.clock),
        },
        "effective_to_gemm": frame_gflops / gemm.gflops,
        "coop_dispatches_per_frame": coop_total,
        "gemm_path": ctx.coop_reason,
        "gpu_memory_bytes": memory,
        "gpu_weight_bytes": engine.gpu_weights().bytes(),
        "warmup_frames": warmup,
        "timed_frames": frames,
        "median_fps": 1.0 / median,
        "p90_fps": 1.0 / p90,
        "median_frame_ms": median * 1e3,
        "p90_frame_ms": p90 * 1e3,
        "sequential_fps": pipelined.map(|(s, _)| frames as f64 / s),
        "pipelined_fps": pipelined.map(|(_, p)| frames as f64 / p),
        "host_encode_ms": encode_median_ms,
        "host_encode_us_per_dispatch": encode_us_per_dispatch,
        "stages": groups_json("stage", &stages, profile, dispatches),
        "ops": groups_json("op", &ops, profile, dispatches),
        "work": groups_json("work", &works, profile, dispatches),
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
        "weights: {load_s:.1} s to load or make; plan: built in {build_s:.1} s (uploads and pipelines), {} dispatches per frame ({coop_total} on cooperative matrices), {:.1} MiB of GPU memory ({:.1} MiB of it weights, which a second engine of the same file shares)",
        dispatches,
        memory as f64 / (1 << 20) as f64,
        engine.gpu_weights().bytes() as f64 / (1 << 20) as f64
    );
    println!("GEMM path: {}", ctx.coop_reason);
    println!(
        "work: {:.1} GFLOP per frame (matrix products, convolutions and attention's two \
         products, 2 per multiply-add)",
        flops as f64 / 1e9
    );
    println!("frames: {warmup} warm-up, {frames} timed (upload + GPU + reading the map back)");
    print_fps(median, p90);
    if let Some((s, p)) = pipelined {
        println!(
            "pipelined: {frames} frames two in flight at {} fps, against {} fps one at a time ({:.2}x)",
            sig3(frames as f64 / p),
            sig3(frames as f64 / s),
            s / p
        );
    }
    println!(
        "effective rate: {} GFLOPS, against {} GFLOPS of the GEMM probe ({}x{} @ {}x{}, {}): {:.2}",
        sig3(frame_gflops),
        sig3(gemm.gflops),
        probe::SHAPE.0,
        probe::SHAPE.1,
        probe::SHAPE.1,
        probe::SHAPE.2,
        gemm.path,
        frame_gflops / gemm.gflops
    );
    println!(
        "host encode per frame: {:.2} ms, {:.2} us a dispatch (median of {ENCODES}, recording \
         the commands; uploads are in the frame time)",
        encode_median_ms, encode_us_per_dispatch
    );
    if profile {
        println!("GPU ms per stage (timestamp queries, one frame; each dispatch in its own pass):");
    } else {
        println!("dispatches per stage:");
    }
    print_groups("stage", &stages, profile, dispatches);
    if profile {
        println!("GPU ms per op kind (the same frame):");
        let mut by_time: Vec<&Group> = ops.iter().collect();
        by_time.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        print_groups("op", &by_time, profile, dispatches);
        println!("GPU ms per counted op and work per dispatch (tells GEMM shapes apart), the 15 longest:");
        let mut by_time: Vec<&Group> = works.iter().collect();
        by_time.sort_by(|a, b| b.ms.total_cmp(&a.ms));
        by_time.truncate(15);
        print_groups("op, work", &by_time, profile, dispatches);
    }
    Ok(())
}

/// Seconds for `frames` frames with two in flight: each submitted before the one
/// ahead of it is waited for.
fn pipelined_s(engine: &mut Engine, frame: &Frame, frames: usize) -> Result<f64> {
    let t = Instant::now();
    let mut ahead = engine.submit(frame)?;
    for _ in 1..frames {
        let next = engine.submit(frame)?;
        engine.wait(ahead)?;
        ahead = next;
    }
    engine.wait(ahead)?;
    Ok(t.elapsed().as_secs_f64())
}

/// `groups` for the JSON report, each named under `what`.
fn groups_json(
    what: &str,
    groups: &[Group],
    profile: bool,
    dispatches: usize,
) -> serde_json::Value {
    let rows = groups.iter().map(|g| {
        serde_json::json!({
            what: g.name,
            "gpu_ms": profile.then_some(g.ms),
            "gflop": g.flops as f64 / 1e9,
            "effective_gflops": (profile && g.flops > 0).then(|| gflops(g.flops, g.ms)),
            "dispatches": g.dispatches,
            "dispatch_share": g.dispatches as f64 / dispatches as f64,
            "coop_dispatches": g.coop,
        })
    });
    rows.collect()
}

/// GFLOPS of `flops` in `ms`.
fn gflops(flops: u64, ms: f64) -> f64 {
    flops as f64 / (ms / 1e3) / 1e9
}

/// A table of `groups` with a row of their sums: GPU ms and share where `profile`, GFLOP,
/// effective GFLOPS, dispatches and their share of `dispatches`, cooperative ones.
fn print_groups<G: std::borrow::Borrow<Group>>(
    what: &str,
    groups: &[G],
    profile: bool,
    dispatches: usize,
) {
    println!(
        "  {what:<22} {:>10}  {:>6}  {:>8}  {:>8}  {:>10}  {:>6}  {:>5}",
        "ms", "share", "GFLOP", "GFLOPS", "dispatches", "share", "coop"
    );
    let gpu_total: f64 = groups.iter().map(|g| g.borrow().ms).sum();
    let flops: u64 = groups.iter().map(|g| g.borrow().flops).sum();
    let rate = |flops: u64, ms: f64| match (profile, flops) {
        (true, f) if f > 0 => sig3(gflops(f, ms)),
        _ => "-".into(),
    };
    for g in groups {
        let g = g.borrow();
        let name = if g.name.is_empty() {
            "(other)"
        } else {
            &g.name
        };
        let (ms, share) = match profile {
            true => (
                format!("{:.2}", g.ms),
                format!("{:.1}%", 100.0 * g.ms / gpu_total),
            ),
            false => ("-".into(), "-".into()),
        };
        println!(
            "  {name:<22} {ms:>10}  {share:>6}  {:>8.2}  {:>8}  {:>10}  {:>5.1}%  {:>5}",
            g.flops as f64 / 1e9,
            rate(g.flops, g.ms),
            g.dispatches,
            100.0 * g.dispatches as f64 / dispatches as f64,
            g.coop
        );
    }
    let ms = match profile {
        true => format!("{gpu_total:.2}"),
        false => "-".into(),
    };
    let rows: usize = groups.iter().map(|g| g.borrow().dispatches).sum();
    println!(
        "  {:<22} {ms:>10}  {:>6}  {:>8.2}  {:>8}  {rows:>10}",
        "sum",
        "",
        flops as f64 / 1e9,
        rate(flops, gpu_total)
    );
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
