//! `otdrive eval` as a user runs it, on a small dataset in ORFD's layout.

mod common;
use common::*;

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
    assert_contains_all(
        &table,
        &[
            "testing split, 4 frames",
            "Acc",
            "mIoU",
            "known",
            "unknown",
            "all",
        ],
    );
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
