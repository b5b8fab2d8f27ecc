//! `otdrive segment` as a user runs it: synthetic frames, ORFD's files on both executors,
//! and folders of frames.

mod common;
use common::*;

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
