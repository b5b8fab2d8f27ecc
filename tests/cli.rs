//! The `otdrive` binary as a user runs it.

use std::process::Command;

fn otdrive(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .args(args)
        .output()
        .expect("running otdrive")
}

#[test]
fn info_names_the_adapter_backend_features_and_limits() {
    let out = otdrive(&["info"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "otdrive info failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for needle in [
        "adapter:",
        "driver:",
        "backend:",
        "SHADER_F16 yes",
        "SUBGROUP",
        "TIMESTAMP_QUERY",
        "path:",
        "max_storage_buffer_binding_size",
    ] {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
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
    for needle in ["info", "segment", "eval", "OTDRIVE_ADAPTER"] {
        assert!(top.contains(needle), "`{needle}` missing from:\n{top}");
    }
    let seg = help(env!("CARGO_BIN_EXE_otdrive"), &["segment", "--help"]);
    for needle in [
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
    ] {
        assert!(seg.contains(needle), "`{needle}` missing from:\n{seg}");
    }
    let eval = help(env!("CARGO_BIN_EXE_otdrive"), &["eval", "--help"]);
    for needle in [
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
    ] {
        assert!(eval.contains(needle), "`{needle}` missing from:\n{eval}");
    }
    let bench = help(env!("CARGO_BIN_EXE_otdrive-bench"), &["--help"]);
    for needle in [
        "--frames",
        "--warmup",
        "[default: 720]",
        "[default: 1280]",
        "--json",
        "--no-profile",
        "--backend",
    ] {
        assert!(bench.contains(needle), "`{needle}` missing from:\n{bench}");
    }
    let conv = help(env!("CARGO_BIN_EXE_otdrive-convert"), &["--help"]);
    for needle in ["<IN>", "-o, --out", "--config", "--check", "--report"] {
        assert!(conv.contains(needle), "`{needle}` missing from:\n{conv}");
    }
}

/// A fresh directory under the system's temp dir for one test's files.
fn scratch(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("otdrive-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn assert_ok(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn segment_synthetic_writes_mask_overlay_json_and_dump() {
    let d = scratch("synthetic");
    let p = |f: &str| d.join(f).to_str().unwrap().to_string();
    let out = otdrive(&[
        "segment",
        "--synthetic",
        "--config",
        "tiny",
        "--out",
        &p("mask.png"),
        "--overlay",
        &p("over.png"),
        "--json",
        &p("result.json"),
        "--dump",
        &p("dump.safetensors"),
        "--mask",
        &p("decision.png"),
    ]);
    assert_ok(&out);
    let decision = image::open(d.join("decision.png")).unwrap();
    assert_eq!(decision.color(), image::ColorType::L8);
    assert!(decision
        .to_luma8()
        .pixels()
        .all(|p| p[0] == 0 || p[0] == 255));
    let mask = image::open(d.join("mask.png")).unwrap();
    assert_eq!((mask.width(), mask.height()), (1280, 720));
    let over = image::open(d.join("over.png")).unwrap();
    assert_eq!(over.color(), image::ColorType::Rgb8);
    assert_eq!((over.width(), over.height()), (1280, 720));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("result.json")).unwrap()).unwrap();
    for k in [
        "scene",
        "most_likely",
        "timings_ms",
        "traversable_share",
        "executor",
    ] {
        assert!(json.get(k).is_some(), "result.json lacks `{k}`: {json}");
    }
    let weather: f64 = json["scene"]["weather"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_f64().unwrap())
        .sum();
    assert!(
        (weather - 1.0).abs() < 1e-3,
        "weather marginals sum to {weather}"
    );
    let dump = otdrive::model::dump::read(&d.join("dump.safetensors")).unwrap();
    for n in [
        "input.rgb",
        "sag.joint",
        "pixel.mask_features",
        "dec.3.mask",
        "seg.prob",
    ] {
        assert!(dump.contains_key(n), "dump lacks `{n}`");
    }
    assert_eq!(dump["seg.prob"].shape, [2, 720, 1280]);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn segment_reads_orfd_files_on_both_backends() {
    let d = scratch("orfd");
    let (w, h) = (97u32, 61u32);
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 2) as u8, (y * 3) as u8, 90]))
        .save(d.join("rgb.png"))
        .unwrap();
    image::ImageBuffer::<image::Luma<u16>, _>::from_fn(w, h, |_, y| {
        image::Luma([if y < 20 { 0 } else { (256 * 400 / y) as u16 }])
    })
    .save(d.join("depth.png"))
    .unwrap();
    std::fs::write(d.join("calib.txt"), "cam_K: 80 0 48.5 0 80 30.5 0 0 1\n").unwrap();
    image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, _| {
        image::Rgb([x as u16 * 600, 30000, 65535])
    })
    .save(d.join("normal.png"))
    .unwrap();
    let p = |f: &str| d.join(f).to_str().unwrap().to_string();
    let rgb = p("rgb.png");
    let mut maps = Vec::new();
    for (backend, normals) in [
        ("gpu", vec!["--depth", "depth.png", "--calib", "calib.txt"]),
        ("cpu", vec!["--depth", "depth.png", "--calib", "calib.txt"]),
        ("gpu", vec!["--normal", "normal.png"]),
    ] {
        let normals: Vec<String> = normals
            .iter()
            .map(|a| {
                if a.ends_with(".png") || a.ends_with(".txt") {
                    p(a)
                } else {
                    a.to_string()
                }
            })
            .collect();
        let mask = p(&format!("mask-{backend}-{}.png", normals.len()));
        let mut args = vec!["segment", "--synthetic", "--config", "tiny", "--rgb", &rgb];
        args.extend(normals.iter().map(String::as_str));
        args.extend(["--backend", backend, "--out", &mask]);
        let out = otdrive(&args);
        assert_ok(&out);
        maps.push(image::open(&mask).unwrap().to_luma8());
    }
    // The two executors' 8-bit maps agree within a grey level or two (issue 4's 1e-2).
    let worst = maps[0]
        .pixels()
        .zip(maps[1].pixels())
        .map(|(a, b)| (a[0] as i32 - b[0] as i32).abs())
        .max()
        .unwrap();
    assert!(
        worst <= 3,
        "gpu and cpu masks differ by {worst} grey levels"
    );
    std::fs::remove_dir_all(&d).unwrap();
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

/// Frame `i` of a folder as ORFD names its files: `rgb/STAMP.png` (48x36), `depth/STAMP.png`
/// (uint16 metres x 256, a ground plane) and `calib/STAMP.txt`, in `[rgb, depth, calib]`.
fn frame_files(dirs: &[&std::path::Path; 3], stamp: &str, i: usize) {
    let (w, h) = (48u32, 36u32);
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 7) as u8, 60 * i as u8])
    })
    .save(dirs[0].join(format!("{stamp}.png")))
    .unwrap();
    image::ImageBuffer::<image::Luma<u16>, _>::from_fn(w, h, |_, y| {
        image::Luma([(256 * (60 - y)) as u16])
    })
    .save(dirs[1].join(format!("{stamp}.png")))
    .unwrap();
    std::fs::write(
        dirs[2].join(format!("{stamp}.txt")),
        "cam_K: 40 0 24 0 40 18 0 0 1\n",
    )
    .unwrap();
}

#[test]
fn segment_a_folder_names_each_output_after_its_frame() {
    let d = scratch("folder");
    for sub in ["rgb", "depth", "calib", "out", "mask"] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
    }
    let (w, h) = (48u32, 36u32);
    for (i, stamp) in ["1623721491895", "1623721491995"].iter().enumerate() {
        frame_files(
            &[&d.join("rgb"), &d.join("depth"), &d.join("calib")],
            stamp,
            i,
        );
    }
    let p = |f: &str| d.join(f).to_str().unwrap().to_string();
    let (rgb, depth, calib) = (p("rgb"), p("depth"), p("calib"));
    let folder = |outputs: &[&str]| {
        let mut args = vec![
            "segment",
            "--synthetic",
            "--config",
            "tiny",
            "--rgb",
            &rgb,
            "--depth",
            &depth,
            "--calib",
            &calib,
        ];
        args.extend(outputs);
        otdrive(&args)
    };
    let out = folder(&["--out", &p("out"), "--mask", &p("mask")]);
    assert_ok(&out);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("2 frames") && err.contains("1 plan build"),
        "{err}"
    );
    for stamp in ["1623721491895", "1623721491995"] {
        let prob = image::open(d.join("out").join(format!("{stamp}.png"))).unwrap();
        assert_eq!((prob.width(), prob.height()), (w, h));
        let mask = image::open(d.join("mask").join(format!("{stamp}.png")))
            .unwrap()
            .to_luma8();
        assert!(
            mask.pixels().all(|p| p[0] == 0 || p[0] == 255),
            "mono8 0 / 255"
        );
    }
    // Outputs into a folder that is not there: an error naming it, before any frame runs.
    let out = folder(&["--out", &p("missing")]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("missing") && err.contains("--out"),
        "{err}"
    );
    std::fs::remove_dir_all(&d).unwrap();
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
    for needle in [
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
    ] {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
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
fn convert_errors_name_the_file_and_the_problem() {
    let d = scratch("convert");
    let convert = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_otdrive-convert"))
            .args(args)
            .output()
            .unwrap()
    };
    let cut = d.join("cut.safetensors");
    std::fs::write(&cut, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let pth = d.join("model.pth");
    std::fs::write(&pth, b"PK").unwrap();
    let cases = [
        (vec![cut.to_str().unwrap(), "--check"], "cut.safetensors"),
        (vec![pth.to_str().unwrap(), "--check"], "model.pth"),
        (vec![cut.to_str().unwrap()], "-o OUT.safetensors"),
    ];
    for (args, needle) in cases {
        let out = convert(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn convert_gives_one_weight_file_from_both_fixture_formats() {
    // tools/make_fixtures.py: the same tiny checkpoint as an mmcv-style .pth (float32)
    // and as .safetensors (float16).
    let d = scratch("convert-fixtures");
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny");
    let mut files = Vec::new();
    for name in ["tqt_tiny.pth", "tqt_tiny.safetensors"] {
        let out_file = d.join(format!("{name}.weights"));
        let out = Command::new(env!("CARGO_BIN_EXE_otdrive-convert"))
            .arg(fixtures.join(name))
            .args(["-o", out_file.to_str().unwrap(), "--report"])
            .output()
            .unwrap();
        assert_ok(&out);
        let (report, err) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        for needle in [
            "ignored: text_encoder.token_embedding.weight (training-only)",
            "ignored: backbone.rope.freqs_cos (RoPE table: the engine computes its own, checked equal)",
            "for config `tiny`",
        ] {
            assert!(err.contains(needle), "{name}: `{needle}` missing from:\n{err}");
        }
        for needle in [
            "decode_head.transformer_decoder.layers.2.attentions.0.q_proj.weight",
            "decode_head.transformer_decoder.layers.2.attentions.0.attn.in_proj_weight[0/3]",
            "patch_merge1.0.weight + patch_merge1.1.*",
        ] {
            assert!(
                report.contains(needle),
                "{name}: `{needle}` missing from the report"
            );
        }
        files.push(std::fs::read(&out_file).unwrap());
    }
    std::fs::remove_dir_all(&d).unwrap();
    assert!(
        files[0] == files[1],
        "the .pth and .safetensors fixtures gave different files"
    );
}

#[test]
fn eval_scores_the_network_and_its_saved_masks_alike() {
    // ROOT/testing/<two sequences>/{image_data,dense_depth,calib,gt_image}, 48x36 frames.
    let d = scratch("eval");
    let root = d.join("orfd");
    let (w, h) = (48u32, 36u32);
    for (seq, stamps) in [
        ("y0613_1242", ["100", "101"]),
        ("x0609_1923", ["200", "201"]),
    ] {
        let s = root.join("testing").join(seq);
        for sub in ["image_data", "dense_depth", "calib", "gt_image"] {
            std::fs::create_dir_all(s.join(sub)).unwrap();
        }
        for (i, stamp) in stamps.iter().enumerate() {
            let dirs = ["image_data", "dense_depth", "calib"].map(|f| s.join(f));
            frame_files(&[&dirs[0], &dirs[1], &dirs[2]], stamp, i);
            // Traversable (blue > 200) below a horizon that moves with the frame.
            image::RgbImage::from_fn(w, h, |_, y| {
                image::Rgb([0, 0, if y as usize > 14 + 3 * i { 255 } else { 0 }])
            })
            .save(s.join("gt_image").join(format!("{stamp}_fillcolor.png")))
            .unwrap();
        }
    }
    std::fs::write(
        d.join("groups.txt"),
        "known: y0613_1242\nunknown: 0609-1923\n",
    )
    .unwrap();
    std::fs::create_dir_all(d.join("pred")).unwrap();
    let p = |f: &str| d.join(f).to_str().unwrap().to_string();
    let eval = |extra: &[&str], json: &str| {
        let mut args = vec!["eval", root.to_str().unwrap()];
        args.extend(extra);
        let groups = p("groups.txt");
        let json = p(json);
        args.extend(["--groups", &groups, "--json", &json]);
        let out = otdrive(&args);
        assert_ok(&out);
        let table = String::from_utf8_lossy(&out.stdout).into_owned();
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        (table, report)
    };
    let pred = p("pred");
    let (table, net) = eval(
        &[
            "--synthetic",
            "--config",
            "tiny",
            "--save-pred",
            &pred,
            "--markdown",
            &p("r.md"),
        ],
        "net.json",
    );
    for needle in [
        "testing split, 4 frames",
        "Acc",
        "mIoU",
        "known",
        "unknown",
        "all",
    ] {
        assert!(table.contains(needle), "`{needle}` missing from:\n{table}");
    }
    assert!(std::fs::read_to_string(d.join("r.md"))
        .unwrap()
        .contains("| known | 2 |"));
    let (_, files) = eval(&["--pred", &pred], "files.json");
    assert!(files["predictor"]
        .as_str()
        .unwrap()
        .starts_with("masks from"));
    for key in ["overall", "groups"] {
        assert_eq!(
            net[key], files[key],
            "network and --pred reports differ in `{key}`"
        );
    }
    assert_eq!(net["overall"]["pixels"], 4 * 48 * 36);
    // --limit scores the first frames only; a split that is not there is an error.
    let (_, one) = eval(&["--pred", &pred, "--limit", "1"], "one.json");
    assert_eq!(one["overall"]["frames"], 1);
    let no_report = p("none.json");
    let out = otdrive(&[
        "eval",
        root.to_str().unwrap(),
        "--pred",
        &pred,
        "--split",
        "validation",
        "--json",
        &no_report,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("validation"), "{err}");
    // A frame without ground truth: an error naming the file, and no report.
    let gt = root.join("testing/x0609_1923/gt_image/201_fillcolor.png");
    std::fs::remove_file(&gt).unwrap();
    let out = otdrive(&[
        "eval",
        root.to_str().unwrap(),
        "--pred",
        &pred,
        "--json",
        &no_report,
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("201_fillcolor.png"),
        "{err}"
    );
    assert!(
        !std::path::Path::new(&no_report).exists(),
        "a failed eval wrote a report"
    );
    std::fs::remove_dir_all(&d).unwrap();
}
