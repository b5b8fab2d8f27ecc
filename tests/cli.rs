//! The `otdrive` command line as a user meets it: info and adapter choice, help, argument
//! errors, the executor fallback, and the frame benchmark's report.

use std::process::Command;

mod common;
use common::*;

#[test]
fn info_names_the_adapter_backend_features_and_limits() {
    let out = otdrive(&["info"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "otdrive info failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_contains_all(
        &text,
        &[
            "adapter:",
            "driver:",
            "backend:",
            "SHADER_F16 yes",
            "SUBGROUP",
            "TIMESTAMP_QUERY",
            "path:",
            "max_storage_buffer_binding_size",
        ],
    );
    // Each cooperative configuration on its own line, and the path it leads to.
    let coop_lines = text
        .lines()
        .filter(|l| l.trim().starts_with("coop "))
        .count();
    let path = text.lines().find(|l| l.starts_with("path:")).unwrap();
    if coop_lines == 0 {
        assert!(path.contains("plain kernels"), "{path}");
    }
}

#[test]
fn otdrive_coop_on_without_cooperative_matrices_is_an_error_naming_the_adapter() {
    let info = |v: &str| {
        Command::new(env!("CARGO_BIN_EXE_otdrive"))
            .arg("info")
            .env("OTDRIVE_COOP", v)
            .output()
            .unwrap()
    };
    let off = info("off");
    assert_ok(&off);
    let text = String::from_utf8_lossy(&off.stdout);
    assert!(
        text.contains("path:      plain kernels (OTDRIVE_COOP=off)"),
        "{text}"
    );
    let on = info("on");
    let on_text = String::from_utf8_lossy(&on.stdout);
    if on_text.contains("path:      cooperative GEMM") {
        assert_ok(&on);
    } else {
        // This adapter has no usable configuration: `on` must refuse, naming it.
        let err = String::from_utf8_lossy(&on.stderr);
        assert!(!on.status.success());
        assert!(
            err.contains("OTDRIVE_COOP=on") && err.contains("adapter `"),
            "{err}"
        );
    }
    let bad = info("maybe");
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        err.contains("OTDRIVE_COOP=\"maybe\"") && err.contains("`off`"),
        "{err}"
    );
}

#[test]
fn an_adapter_filter_that_matches_nothing_is_a_clear_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .arg("info")
        .env("OTDRIVE_ADAPTER", "no-such-gpu-xyz")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("OTDRIVE_ADAPTER")
            && err.contains("no-such-gpu-xyz")
            && err.contains("matches none"),
        "{err}"
    );
}

#[test]
fn an_unknown_command_prints_usage_suggests_the_nearest_and_exits_2() {
    let out = otdrive(&["segmnet"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unrecognized subcommand 'segmnet'")
            && err.contains("similar subcommand exists: 'segment'")
            && err.contains("Usage:"),
        "{err}"
    );
}

#[test]
fn help_lists_every_command_option_and_default() {
    let help = |bin: &str, args: &[&str]| {
        let out = Command::new(bin).args(args).output().unwrap();
        assert_ok(&out);
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let top = help(env!("CARGO_BIN_EXE_otdrive"), &["--help"]);
    assert_contains_all(&top, &["info", "segment", "eval", "OTDRIVE_ADAPTER"]);
    let seg = help(env!("CARGO_BIN_EXE_otdrive"), &["segment", "--help"]);
    assert_contains_all(
        &seg,
        &[
            "--weights",
            "--synthetic",
            "--config",
            "--seed",
            "--rgb",
            "--depth",
            "--calib",
            "--d2nt",
            "--normal",
            "--out",
            "--mask",
            "--overlay",
            "--json",
            "--dump",
            "--backend",
            "[default: auto]",
            "[default: v3]",
            "[default: eva02_b16_512]",
        ],
    );
    let eval = help(env!("CARGO_BIN_EXE_otdrive"), &["eval", "--help"]);
    assert_contains_all(
        &eval,
        &[
            "<ROOT>",
            "--split",
            "[default: testing]",
            "--pred",
            "--save-pred",
            "--groups",
            "--json",
            "--markdown",
            "--limit",
            "--normal-folder",
            "--backend",
        ],
    );
    let bench = help(env!("CARGO_BIN_EXE_otdrive-bench"), &["--help"]);
    assert_contains_all(
        &bench,
        &[
            "--frames",
            "--warmup",
            "[default: 720]",
            "[default: 1280]",
            "--json",
            "--no-profile",
            "--backend",
        ],
    );
    let conv = help(env!("CARGO_BIN_EXE_otdrive-convert"), &["--help"]);
    assert_contains_all(
        &conv,
        &["<IN>", "-o, --out", "--config", "--check", "--report"],
    );
}

#[test]
fn segment_errors_name_the_problem() {
    let folder = std::env::temp_dir().to_string_lossy().into_owned();
    for (args, needles) in [
        (
            vec![
                "segment",
                "--synthetic",
                "--config",
                "tiny",
                "--out",
                &folder,
            ],
            vec![folder.as_str(), "directory"],
        ),
        // A folder nothing can be written into, even by root (CI runs as root, so a
        // read-only file's permissions would not stop it).
        (
            vec![
                "segment",
                "--synthetic",
                "--config",
                "tiny",
                "--out",
                "/proc/otdrive-mask.png",
            ],
            vec!["/proc/otdrive-mask.png"],
        ),
        (
            vec!["segment", "--rgb", "x.png"],
            vec!["--weights FILE or --synthetic"],
        ),
        (
            vec![
                "segment",
                "--synthetic",
                "--rgb",
                "nope.png",
                "--normal",
                "n.png",
            ],
            vec!["nope.png"],
        ),
        (
            vec!["segment", "--synthetic", "--rgb", "x.png"],
            vec!["give either --normal N.png or both --depth D.png and --calib K.txt"],
        ),
        (
            vec!["segment", "--synthetic", "--bogus"],
            vec!["unexpected argument '--bogus'"],
        ),
        (
            vec!["segment", "--synthetic", "--backnd", "gpu"],
            vec![
                "unexpected argument '--backnd'",
                "similar argument exists: '--backend'",
            ],
        ),
        (
            vec!["segment", "--synthetic", "--backend", "tpu"],
            vec![
                "invalid value 'tpu'",
                "--backend",
                "[possible values: auto, gpu, cpu]",
            ],
        ),
        (
            vec!["segment", "--synthetic", "--d2nt", "v9"],
            vec!["invalid value 'v9'", "[possible values: basic, v2, v3]"],
        ),
        (
            vec!["segment", "--synthetic", "--seed", "minus-one"],
            vec!["invalid value 'minus-one'", "--seed"],
        ),
        (
            vec!["segment", "--synthetic", "--depth", "d.png"],
            vec!["--calib"],
        ),
        (
            vec!["segment", "--weights", "w.safetensors", "--synthetic"],
            vec!["'--weights <W.safetensors>' cannot be used with '--synthetic'"],
        ),
    ] {
        let out = otdrive(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        for needle in needles {
            assert!(
                err.contains(needle),
                "{args:?}: `{needle}` missing from:\n{err}"
            );
        }
    }
}

#[test]
fn backend_auto_falls_back_to_the_cpu_reference_and_gpu_refuses_without_an_adapter() {
    let d = scratch("auto");
    let mask = d.join("mask.png");
    let run = |backend: &str| {
        Command::new(env!("CARGO_BIN_EXE_otdrive"))
            .args(["segment", "--synthetic", "--config", "tiny", "--rgb"])
            .arg(tiny_rgb(&d))
            .args(["--normal"])
            .arg(d.join("normal.png"))
            .args(["--backend", backend, "--mask"])
            .arg(&mask)
            .env("OTDRIVE_ADAPTER", "no-such-gpu-xyz")
            .output()
            .unwrap()
    };
    let auto = run("auto");
    assert_ok(&auto);
    let err = String::from_utf8_lossy(&auto.stderr);
    assert!(
        err.contains("note:")
            && err.contains("CPU reference")
            && err.contains("cpu: the f32 reference"),
        "{err}"
    );
    let m = image::open(&mask).unwrap();
    assert_eq!(m.color(), image::ColorType::L8);
    std::fs::remove_file(&mask).unwrap();
    let gpu = run("gpu");
    assert!(!gpu.status.success());
    let err = String::from_utf8_lossy(&gpu.stderr);
    assert!(
        err.contains("OTDRIVE_ADAPTER") && err.contains("matches none"),
        "{err}"
    );
    assert!(!mask.exists(), "a failed run wrote its output");
    std::fs::remove_dir_all(&d).unwrap();
}

/// A small RGB frame and a normal map beside it; returns the frame's path.
fn tiny_rgb(d: &std::path::Path) -> std::path::PathBuf {
    let (w, h) = (40u32, 30u32);
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 6) as u8, (y * 8) as u8, 90]))
        .save(d.join("rgb.png"))
        .unwrap();
    image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, _| {
        image::Rgb([x as u16 * 1500, 30000, 65535])
    })
    .save(d.join("normal.png"))
    .unwrap();
    d.join("rgb.png")
}

#[test]
fn bench_prints_a_complete_report() {
    let out = Command::new(env!("CARGO_BIN_EXE_otdrive-bench"))
        .args([
            "--config", "tiny", "--frames", "3", "--height", "90", "--width", "160",
        ])
        .output()
        .unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_contains_all(
        &text,
        &[
            "adapter:",
            "dispatches per frame",
            "MiB of GPU memory",
            "fps: median",
            "p90",
            "host encode per frame",
            "GEMM path:",
            "GPU ms per stage",
            "dispatches  ",
            "coop",
            "backbone.rgb",
            "d2nt",
            "mask_decoder",
            "GFLOP per frame",
            "effective rate:",
            "GFLOPS of the GEMM probe",
            "GPU ms per op kind",
            "GPU ms per counted op and work",
            "matmul",
            "layer_norm",
        ],
    );
    let out = Command::new(env!("CARGO_BIN_EXE_otdrive-bench"))
        .args([
            "--config", "tiny", "--frames", "1", "--height", "90", "--width", "160", "--json",
        ])
        .output()
        .unwrap();
    assert_ok(&out);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(json["median_fps"].as_f64().unwrap() > 0.0);
    assert_eq!(json["timed_frames"], 1);
    assert_eq!(json["executor"], "gpu");
    let stages = json["stages"].as_array().unwrap();
    let dispatches: u64 = stages
        .iter()
        .map(|s| s["dispatches"].as_u64().unwrap())
        .sum();
    assert_eq!(json["dispatches_per_frame"].as_u64(), Some(dispatches));
    assert!(json["coop_dispatches_per_frame"].as_u64().unwrap() <= dispatches);
    // The FLOPs per stage, per op kind and per op and work add up to the frame's (the count itself is
    // checked against the config in the library's network tests).
    let gflop = json["gflop_per_frame"].as_f64().unwrap();
    assert!(gflop > 0.0);
    for groups in ["stages", "ops", "work"] {
        let sum: f64 = json[groups]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| g["gflop"].as_f64().unwrap())
            .sum();
        // Sums of the same integers over 1e9, in another order: f64 rounding only.
        assert!(
            (sum - gflop).abs() <= 1e-9 * gflop,
            "{groups}: {sum} != {gflop}"
        );
    }
    // The encode figure per dispatch is the frame's over the dispatches it counts: f64
    // rounding only between the two.
    let encode_ms = json["host_encode_ms"].as_f64().unwrap();
    let per_dispatch = json["host_encode_us_per_dispatch"].as_f64().unwrap();
    assert!(encode_ms > 0.0);
    assert!((per_dispatch * dispatches as f64 - 1e3 * encode_ms).abs() <= 1e-9 * 1e3 * encode_ms);
    let probe = json["gemm_probe"]["gflops"].as_f64().unwrap();
    let effective = json["effective_gflops"].as_f64().unwrap();
    assert!(probe > 0.0 && effective > 0.0);
    // serde_json parses floats to within an ulp or so (without its float_roundtrip
    // feature), so the ratio of two parsed values matches the stored one to ~1e-15.
    let ratio = json["effective_to_gemm"].as_f64().unwrap();
    assert!(
        (ratio - effective / probe).abs() <= 1e-12 * ratio,
        "{ratio}"
    );
    // The CPU reference, named as the executor.
    let out = Command::new(env!("CARGO_BIN_EXE_otdrive-bench"))
        .args([
            "--config",
            "tiny",
            "--height",
            "45",
            "--width",
            "80",
            "--json",
            "--backend",
            "cpu",
        ])
        .output()
        .unwrap();
    assert_ok(&out);
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["executor"], "cpu");
    assert_eq!(json["timed_frames"], 1);
    assert!(json["median_fps"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_pipeline_cache_is_written_where_asked_and_read_back() {
    let dir = scratch("pipeline-cache");
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_otdrive-bench"))
            .args([
                "--config", "tiny", "--frames", "1", "--height", "45", "--width", "80",
            ])
            .env("OTDRIVE_PIPELINE_CACHE", &dir)
            .output()
            .unwrap()
    };
    let info = Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .arg("info")
        .env("OTDRIVE_PIPELINE_CACHE", &dir)
        .output()
        .unwrap();
    assert_ok(&info);
    let text = String::from_utf8_lossy(&info.stdout);
    let line = text
        .lines()
        .find(|l| l.starts_with("pipeline cache: "))
        .unwrap_or_else(|| panic!("no pipeline cache line in:\n{text}"));
    if line.contains("off (the backend has no PIPELINE_CACHE)") {
        eprintln!("skipped: {line}");
        return;
    }
    let file = std::path::PathBuf::from(line.trim_start_matches("pipeline cache: "));
    assert!(file.starts_with(&dir), "{line}");
    assert_ok(&run());
    let first = std::fs::read(&file).expect("the first run writes the cache");
    assert!(!first.is_empty());
    // The second run starts from it and writes it again, whole.
    assert_ok(&run());
    assert!(std::fs::read(&file).unwrap().len() >= first.len());
    std::fs::remove_dir_all(&dir).unwrap();
}
