//! The otdrive command line: `info` describes the GPU, `segment` runs frames (one, or a
//! folder), `eval` scores a dataset split in ORFD's layout.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use clap::{Parser, Subcommand};
use otdrive::cli::{progress, WeightArgs};
use otdrive::engine::Output;
use otdrive::eval::{self, dataset, Predictor};
use otdrive::io::NormalFiles;
use otdrive::model::dump;
use otdrive::model::frame::Frame;
use otdrive::ops::d2nt::Version;
use otdrive::runner::{self, Executor, Runner};
use otdrive::{io, Config, Error, GpuContext, Result};

/// OT-Drive traversable-area segmentation on any GPU.
#[derive(Parser)]
#[command(name = "otdrive", version, after_help = ENVIRONMENT)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

const ENVIRONMENT: &str = "Environment:
  WGPU_BACKEND      restrict the backends (vulkan, metal, dx12)
  OTDRIVE_ADAPTER   pick the adapter whose name contains this text
  OTDRIVE_COOP      off | auto | on: the cooperative-matrix path";

#[derive(Subcommand)]
enum Command {
    /// Print the adapter, driver, backend, features and limits otdrive uses
    Info,
    /// Segment one frame, or every frame of a folder, into the traversable map
    Segment(SegmentArgs),
    /// Score a split of a dataset in ORFD's layout: IoU, F1, precision, recall, accuracy
    Eval(EvalArgs),
}

/// The D2NT versions.
const D2NT: [&str; 3] = ["basic", "v2", "v3"];

#[derive(clap::Args)]
struct SegmentArgs {
    #[command(flatten)]
    weights: WeightArgs,
    /// Deterministic synthetic weights (with --config and --seed)
    #[arg(long, conflicts_with = "weights")]
    synthetic: bool,
    /// The camera frame (PNG), or a folder of them; with --synthetic it may be left out
    /// for a synthetic 1280x720 frame with depth
    #[arg(long, value_name = "IMG|DIR")]
    rgb: Option<PathBuf>,
    /// ORFD depth (uint16 metres x 256), or a folder of them named as the frames
    #[arg(
        long,
        value_name = "D.png|DIR",
        requires = "calib",
        conflicts_with = "normal"
    )]
    depth: Option<PathBuf>,
    /// Calibration (`cam_K: fx 0 u0 0 fy v0 0 0 1`), or a folder of STAMP.txt
    #[arg(long, value_name = "K.txt|DIR", requires = "depth")]
    calib: Option<PathBuf>,
    /// The D2NT version that turns depth into normals
    #[arg(long, value_name = "VERSION", default_value = "v3", value_parser = D2NT)]
    d2nt: String,
    /// ORFD's precomputed 16-bit normal PNG, or a folder of them
    #[arg(long, value_name = "N.png|DIR")]
    normal: Option<PathBuf>,
    /// 8-bit traversable probability (a folder with --rgb DIR)
    #[arg(long, value_name = "PNG|DIR")]
    out: Option<PathBuf>,
    /// The traversable decision as mono8 (0 / 255), the form `eval --pred` scores
    #[arg(long, value_name = "PNG|DIR")]
    mask: Option<PathBuf>,
    /// The frame with the traversable area tinted green
    #[arg(long, value_name = "PNG|DIR")]
    overlay: Option<PathBuf>,
    /// Scene marginals, most likely weather/light/road, timings
    #[arg(long, value_name = "JSON|DIR")]
    json: Option<PathBuf>,
    /// Every intermediate tensor (DESIGN.md section 2), f32; one frame only
    #[arg(long, value_name = "FILE.safetensors")]
    dump: Option<PathBuf>,
    /// The GPU where one is found, else the CPU reference
    #[arg(long, value_enum, default_value_t = Executor::Auto)]
    backend: Executor,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Dataset root: ROOT/{training,validation,testing}/<sequence>/{image_data,dense_depth,calib,gt_image}
    root: PathBuf,
    /// The split to score
    #[arg(long, default_value = "testing", value_parser = dataset::SPLITS)]
    split: String,
    #[command(flatten)]
    weights: WeightArgs,
    /// Deterministic synthetic weights (with --config and --seed)
    #[arg(long, conflicts_with = "weights")]
    synthetic: bool,
    /// Score the mono8 masks in DIR (DIR/<stamp>.png) instead of running the network
    #[arg(long, value_name = "DIR", conflicts_with_all = ["weights", "synthetic", "save_pred"])]
    pred: Option<PathBuf>,
    /// Also write the network's decision masks to DIR/<stamp>.png (what --pred scores)
    #[arg(long, value_name = "DIR")]
    save_pred: Option<PathBuf>,
    /// Normals from this folder beside image_data (tqt: surface_normal_d2net_v3)
    /// instead of D2NT on dense_depth
    #[arg(long, value_name = "FOLDER")]
    normal_folder: Option<String>,
    /// The D2NT version that turns depth into normals
    #[arg(long, value_name = "VERSION", default_value = "v3", value_parser = D2NT)]
    d2nt: String,
    /// Groups of sequences, one per line: `name: sequence sequence ...`
    #[arg(long, value_name = "FILE")]
    groups: Option<PathBuf>,
    /// Write the report as JSON
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Write the summary as a Markdown table
    #[arg(long, value_name = "FILE")]
    markdown: Option<PathBuf>,
    /// Score only the first N frames
    #[arg(long, value_name = "N")]
    limit: Option<usize>,
    /// The GPU where one is found, else the CPU reference
    #[arg(long, value_enum, default_value_t = Executor::Auto)]
    backend: Executor,
}

fn main() -> ExitCode {
    let result = match Cli::parse().command {
        Command::Info => GpuContext::new().map(|ctx| print!("{}", ctx.describe())),
        Command::Segment(a) => segment(&a),
        Command::Eval(a) => evaluate(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn io_err(p: &Path, e: impl std::fmt::Display) -> Error {
    Error::Io(format!("{}: {e}", p.display()))
}

/// The GPU context `--backend` asks for (`None`: the CPU reference).
fn open(backend: Executor) -> Result<Option<Arc<GpuContext>>> {
    runner::open(backend, &mut |note| eprintln!("note: {note}"))
}

/// One frame's input files and where its outputs go.
struct Job {
    rgb: PathBuf,
    /// `None` only for the synthetic frame.
    normals: Option<NormalFiles>,
    out: Outputs,
}

#[derive(Default)]
struct Outputs {
    prob: Option<PathBuf>,
    mask: Option<PathBuf>,
    overlay: Option<PathBuf>,
    json: Option<PathBuf>,
}

/// The frames `--rgb` names: one file, or every PNG of a folder, whose depth, calibration,
/// normals and outputs are named after it inside the other folders.
fn jobs(a: &SegmentArgs, rgb: &Path, version: Version) -> Result<Vec<Job>> {
    let normals = |normal: Option<PathBuf>, depth: Option<PathBuf>, calib: Option<PathBuf>| match (
        normal,
        depth.zip(calib),
    ) {
        (Some(n), None) => Ok(NormalFiles::Png(n)),
        (None, Some((depth, calib))) => Ok(NormalFiles::Depth {
            depth,
            calib,
            version,
        }),
        _ => Err(Error::Config(
            "give either --normal N.png or both --depth D.png and --calib K.txt".into(),
        )),
    };
    if !rgb.is_dir() {
        return Ok(vec![Job {
            rgb: rgb.to_path_buf(),
            normals: Some(normals(a.normal.clone(), a.depth.clone(), a.calib.clone())?),
            out: Outputs {
                prob: a.out.clone(),
                mask: a.mask.clone(),
                overlay: a.overlay.clone(),
                json: a.json.clone(),
            },
        }]);
    }
    if a.dump.is_some() {
        return Err(Error::Config(
            "--dump takes one frame, not --rgb DIR".into(),
        ));
    }
    let mut names: Vec<String> = std::fs::read_dir(rgb)
        .map_err(|e| io_err(rgb, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".png"))
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(io_err(rgb, "no .png frames in this folder"));
    }
    let inside = |dir: &Option<PathBuf>, what: &str| -> Result<()> {
        match dir {
            Some(d) if !d.is_dir() => {
                Err(io_err(d, format!("{what} must be a folder with --rgb DIR")))
            }
            _ => Ok(()),
        }
    };
    for (d, what) in [
        (&a.depth, "--depth"),
        (&a.calib, "--calib"),
        (&a.normal, "--normal"),
        (&a.out, "--out"),
        (&a.mask, "--mask"),
        (&a.overlay, "--overlay"),
        (&a.json, "--json"),
    ] {
        inside(d, what)?;
    }
    names
        .iter()
        .map(|n| {
            let stem = n.trim_end_matches(".png");
            let at = |d: &Option<PathBuf>, f: &str| d.as_ref().map(|d| d.join(f));
            Ok(Job {
                rgb: rgb.join(n),
                normals: Some(normals(
                    at(&a.normal, n),
                    at(&a.depth, n),
                    at(&a.calib, &format!("{stem}.txt")),
                )?),
                out: Outputs {
                    prob: at(&a.out, n),
                    mask: at(&a.mask, n),
                    overlay: at(&a.overlay, n),
                    json: at(&a.json, &format!("{stem}.json")),
                },
            })
        })
        .collect()
}

fn segment(a: &SegmentArgs) -> Result<()> {
    if a.weights.weights.is_none() && !a.synthetic {
        return Err(Error::Config("give --weights FILE or --synthetic".into()));
    }
    let version = Version::parse(&a.d2nt)?;
    let jobs = match &a.rgb {
        Some(rgb) => jobs(a, rgb, version)?,
        None if a.synthetic => {
            eprintln!("no --rgb: using a synthetic 1280x720 frame with depth (D2NT v3)");
            vec![Job {
                rgb: PathBuf::new(),
                normals: None,
                out: Outputs {
                    prob: a.out.clone(),
                    mask: a.mask.clone(),
                    overlay: a.overlay.clone(),
                    json: a.json.clone(),
                },
            }]
        }
        None => return Err(Error::Config("--rgb IMG is required".into())),
    };
    let (weights, source) = a.weights.load()?;
    let c = weights
        .config
        .clone()
        .expect("loaded weights carry a config");
    let ctx = open(a.backend)?;
    let mut runner = Runner::new(&weights, ctx.as_ref());
    let executor = runner.executor();
    let bar = (jobs.len() > 1).then(|| progress(jobs.len()));
    for job in &jobs {
        let frame = match &job.normals {
            Some(n) => io::load_frame(&job.rgb, n)?,
            None => Frame::synthetic(720, 1280, 0),
        };
        let t0 = Instant::now();
        let builds = runner.builds;
        let (out, dumps) = runner.run(&frame, a.dump.is_some())?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let built = runner.builds > builds;
        if bar.is_none() {
            eprintln!(
                "{source}, {executor}, frame {}x{}: {ms:.0} ms{}; traversable {:.1}%",
                frame.rgb.shape[1],
                frame.rgb.shape[0],
                if built { " with the plan's build" } else { "" },
                100.0 * out.traversable_share()
            );
        }
        write_outputs(&job.out, &frame, &out, &c, &executor, ms)?;
        if let (Some(p), Some(d)) = (&a.dump, dumps.as_ref()) {
            dump::write(p, d)?;
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish();
        eprintln!(
            "{} frames by {executor} ({source}), {} plan build(s)",
            jobs.len(),
            runner.builds
        );
    }
    Ok(())
}

fn write_outputs(
    o: &Outputs,
    frame: &Frame,
    out: &Output,
    c: &Config,
    executor: &str,
    ms: f64,
) -> Result<()> {
    if let Some(p) = &o.prob {
        io::save_mask_png(out, p)?;
    }
    if let Some(p) = &o.mask {
        io::save_decision_png(out, p)?;
    }
    if let Some(p) = &o.overlay {
        io::save_overlay_png(&frame.rgb, out, p)?;
    }
    if let Some(p) = &o.json {
        io::write_atomic(p, (result_json(c, out, executor, ms) + "\n").as_bytes())?;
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

fn result_json(c: &Config, out: &Output, executor: &str, frame_ms: f64) -> String {
    let (w, bw) = marginal(&c.scene.weather, &out.weather);
    let (l, bl) = marginal(&c.scene.light, &out.light);
    let (r, br) = marginal(&c.scene.road, &out.road);
    let v = serde_json::json!({
        "config": c.name,
        "executor": executor,
        "frame": { "height": out.prob.shape[1], "width": out.prob.shape[2] },
        "traversable_share": out.traversable_share(),
        "scene": { "weather": w, "light": l, "road": r },
        "most_likely": { "weather": bw, "light": bl, "road": br },
        "timings_ms": { "frame": frame_ms },
    });
    serde_json::to_string_pretty(&v).expect("a JSON value serialises")
}

fn evaluate(a: &EvalArgs) -> Result<()> {
    let normals = match &a.normal_folder {
        Some(f) => dataset::Normals::Folder(f.clone()),
        None => dataset::Normals::Depth(Version::parse(&a.d2nt)?),
    };
    if a.pred.is_none() && a.weights.weights.is_none() && !a.synthetic {
        return Err(Error::Config(
            "give --weights FILE (or --synthetic) to run the network, or --pred DIR to score masks on disk".into(),
        ));
    }
    let groups = match &a.groups {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| io_err(p, e))?;
            dataset::parse_groups(&text, p)?
        }
        None => Vec::new(),
    };
    if let Some(d) = a.save_pred.as_ref().filter(|d| !d.is_dir()) {
        return Err(io_err(d, "--save-pred must be an existing folder"));
    }
    let mut samples = dataset::list(&a.root, &a.split, &normals)?;
    eval::check_groups(&a.split, &samples, &groups)?;
    if let Some(n) = a.limit {
        samples.truncate(n.max(1));
    }
    let bar = progress(samples.len());
    let mut tick = |i: usize| bar.set_position(i as u64);
    let report = match &a.pred {
        Some(dir) => eval::evaluate(
            &a.split,
            &samples,
            Predictor::Files(dir.clone()),
            &groups,
            &mut tick,
        )?,
        None => {
            let (weights, source) = a.weights.load()?;
            let ctx = open(a.backend)?;
            let mut runner = Runner::new(&weights, ctx.as_ref());
            eprintln!("{source} on {}", runner.executor());
            let pred = Predictor::Network {
                runner: &mut runner,
                save: a.save_pred.clone(),
            };
            eval::evaluate(&a.split, &samples, pred, &groups, &mut tick)?
        }
    };
    bar.finish_and_clear();
    print!("{}", report.table());
    if let Some(p) = &a.json {
        io::write_atomic(p, report.json().as_bytes())?;
    }
    if let Some(p) = &a.markdown {
        io::write_atomic(p, report.markdown().as_bytes())?;
    }
    Ok(())
}
