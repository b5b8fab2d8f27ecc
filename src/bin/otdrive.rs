//! The otdrive command line: `info` describes the GPU, `segment` runs one frame.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use otdrive::cli::{self, Args};
use otdrive::engine::Output;
use otdrive::model::cpu::CpuBackend;
use otdrive::model::dump;
use otdrive::model::frame::{self, Frame, NormalSource};
use otdrive::ops::d2nt::{Intrinsics, Version};
use otdrive::{io, Config, Engine, Error, GpuContext, Result};

const USAGE: &str = "usage: otdrive <command> [options]

commands:
  info      print the adapter, driver, backend, features and limits otdrive uses
  segment   run one frame and write the traversable map

segment options:
  --weights W.safetensors      the engine's weight file (see otdrive-convert), or
  --synthetic                  deterministic synthetic weights, with
    --config NAME              eva02_b16_512 (default) or tiny, and --seed N
  --rgb IMG                    the camera frame (PNG); with --synthetic it may be left
                               out for a synthetic 1280x720 frame with depth
  --depth D.png --calib K.txt  ORFD depth (uint16 metres x 256) and calibration
                               (`cam_K: fx 0 u0 0 fy v0 0 0 1`), normals by D2NT
    --d2nt basic|v2|v3         the D2NT version (default v3)
  --normal N.png               or ORFD's precomputed 16-bit normal PNG
  --out mask.png               8-bit traversable probability
  --overlay over.png           the frame with the traversable area tinted green
  --json result.json           scene marginals, most likely weather/light/road, timings
  --dump FILE.safetensors      every intermediate tensor (DESIGN.md section 2), f32
  --backend gpu|cpu            gpu (default) or the f32 CPU reference

environment:
  WGPU_BACKEND      restrict the backends (vulkan, metal, dx12)
  OTDRIVE_ADAPTER   pick the adapter whose name contains this text";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("info") => GpuContext::new().map(|ctx| print!("{}", ctx.describe())),
        Some("segment") => segment(&args[1..]),
        Some("-h") | Some("--help") | Some("help") => {
            println!("{USAGE}");
            Ok(())
        }
        Some(other) => {
            eprintln!("error: unknown command `{other}`\n\n{USAGE}");
            return ExitCode::from(2);
        }
        None => {
            eprintln!("{USAGE}");
            return ExitCode::from(2);
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// The frame the options name.
fn read_frame(a: &Args) -> Result<Frame> {
    let Some(rgb_path) = a.path("rgb") else {
        if a.has("synthetic") {
            eprintln!("no --rgb: using a synthetic 1280x720 frame with depth (D2NT v3)");
            return Ok(Frame::synthetic(720, 1280, 0));
        }
        return Err(Error::Config("--rgb IMG is required".into()));
    };
    let rgb = io::load_rgb(&rgb_path)?;
    let normal = match (a.path("normal"), a.path("depth"), a.path("calib")) {
        (Some(n), None, None) => NormalSource::Png(io::load_normal_png(&n)?),
        (None, Some(d), Some(k)) => {
            let text = std::fs::read_to_string(&k)
                .map_err(|e| Error::Io(format!("{}: {e}", k.display())))?;
            NormalSource::Depth {
                depth: io::load_depth_png(&d)?,
                intrinsics: Intrinsics::from_calib(&text)?,
                version: Version::parse(a.value("d2nt").unwrap_or("v3"))?,
            }
        }
        _ => {
            return Err(Error::Config(
                "give either --normal N.png or both --depth D.png and --calib K.txt".into(),
            ))
        }
    };
    Ok(Frame { rgb, normal })
}

fn segment(args: &[String]) -> Result<()> {
    let a = Args::parse(
        args,
        &[
            "weights", "config", "seed", "rgb", "depth", "calib", "d2nt", "normal", "out",
            "overlay", "json", "dump", "backend",
        ],
        &["synthetic"],
    )?;
    if !a.has("weights") && !a.has("synthetic") {
        return Err(Error::Config("give --weights FILE or --synthetic".into()));
    }
    let (weights, source) = cli::weights(&a, "eva02_b16_512")?;
    let frame = read_frame(&a)?;
    let c = weights.config.clone().expect("weights carry a config");
    let backend = a.value("backend").unwrap_or("gpu");
    let t0 = Instant::now();
    let (out, dumps, build_ms, frame_ms, adapter) = match backend {
        "gpu" => {
            let ctx = GpuContext::new()?;
            let mut engine = Engine::new(&ctx, &weights, &frame)?;
            let build = t0.elapsed().as_secs_f64() * 1e3;
            let t1 = Instant::now();
            let out = engine.run(&frame)?;
            let run = t1.elapsed().as_secs_f64() * 1e3;
            let dumps = match a.has("dump") {
                true => Some(engine.model.read_dumps(&ctx)?),
                false => None,
            };
            (out, dumps, build, run, ctx.info.name.clone())
        }
        "cpu" => {
            let mut cpu = CpuBackend::new(&weights);
            frame::forward(&mut cpu, &c, &frame)?;
            let run = t0.elapsed().as_secs_f64() * 1e3;
            let d = &cpu.dumps;
            let out = Output {
                prob: d["seg.prob"].clone(),
                weather: d["sag.weather"].data.clone(),
                light: d["sag.light"].data.clone(),
                road: d["sag.road"].data.clone(),
            };
            (
                out,
                Some(cpu.dumps),
                0.0,
                run,
                "CPU reference (f32)".to_string(),
            )
        }
        other => return Err(Error::Config(format!("--backend {other}: use gpu or cpu"))),
    };
    eprintln!(
        "{source}, {} frame {}x{}: build {build_ms:.0} ms, frame {frame_ms:.0} ms; traversable {:.1}%",
        adapter,
        frame.rgb.shape[1],
        frame.rgb.shape[0],
        100.0 * out.traversable_share()
    );
    if let Some(p) = a.path("out") {
        io::save_mask_png(&out, &p)?;
    }
    if let Some(p) = a.path("overlay") {
        io::save_overlay_png(&frame.rgb, &out, &p)?;
    }
    if let Some(p) = a.path("json") {
        let text = result_json(&c, &out, backend, &adapter, build_ms, frame_ms);
        std::fs::write(&p, text + "\n").map_err(|e| Error::Io(format!("{}: {e}", p.display())))?;
    }
    if let (Some(p), Some(d)) = (a.path("dump"), dumps.as_ref()) {
        dump::write(Path::new(&p), d)?;
    }
    Ok(())
}

/// Names to probabilities, and the most likely name.
fn marginal(names: &[String], p: &[f32]) -> (BTreeMap<String, f32>, String) {
    let map = names.iter().cloned().zip(p.iter().copied()).collect();
    let best = names
        .iter()
        .zip(p)
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(n, _)| n.clone())
        .unwrap_or_default();
    (map, best)
}

fn result_json(
    c: &Config,
    out: &Output,
    backend: &str,
    adapter: &str,
    build: f64,
    frame: f64,
) -> String {
    let (w, bw) = marginal(&c.scene.weather, &out.weather);
    let (l, bl) = marginal(&c.scene.light, &out.light);
    let (r, br) = marginal(&c.scene.road, &out.road);
    let v = serde_json::json!({
        "config": c.name,
        "backend": backend,
        "adapter": adapter,
        "frame": { "height": out.prob.shape[1], "width": out.prob.shape[2] },
        "traversable_share": out.traversable_share(),
        "scene": { "weather": w, "light": l, "road": r },
        "most_likely": { "weather": bw, "light": bl, "road": br },
        "timings_ms": { "build": build, "frame": frame },
    });
    serde_json::to_string_pretty(&v).expect("a JSON value serialises")
}
