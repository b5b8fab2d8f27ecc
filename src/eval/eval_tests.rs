//! `evaluate` on a small dataset in ORFD's layout built in a scratch folder: two sequences
//! of 8x6 frames whose ground truth is painted from known masks, scored from masks on
//! disk (so every figure is known by hand) and through the network.

use std::path::{Path, PathBuf};

use image::{GrayImage, ImageBuffer, Luma, Rgb, RgbImage};

use super::dataset::{self, Normals};
use super::*;
use crate::model::network;
use crate::model::weights::Weights;
use crate::ops::d2nt::Version;
use crate::runner::Runner;
use crate::testing::scratch_dir;
use crate::Config;

const W: u32 = 8;
const H: u32 = 6;

/// Traversable where `f(x, y)`; as ORFD paints it (blue > 200 is traversable; the red and
/// green channels must not matter, so they vary).
fn paint_truth(path: &Path, f: impl Fn(u32, u32) -> bool) {
    RgbImage::from_fn(W, H, |x, y| {
        let b = if f(x, y) { 255 } else { 40 };
        Rgb([(x * 30) as u8, 250, b])
    })
    .save(path)
    .unwrap();
}

fn mask(path: &Path, f: impl Fn(u32, u32) -> bool) {
    GrayImage::from_fn(W, H, |x, y| Luma([if f(x, y) { 255 } else { 0 }]))
        .save(path)
        .unwrap();
}

/// One frame's RGB, depth and calibration (the network path reads them).
fn frame_files(seq: &Path, stamp: &str) {
    RgbImage::from_fn(W, H, |x, y| Rgb([(x * 25) as u8, (y * 40) as u8, 120]))
        .save(seq.join("image_data").join(format!("{stamp}.png")))
        .unwrap();
    ImageBuffer::<Luma<u16>, _>::from_fn(W, H, |_, y| Luma([(256 * (20 - y)) as u16]))
        .save(seq.join("dense_depth").join(format!("{stamp}.png")))
        .unwrap();
    std::fs::write(
        seq.join("calib").join(format!("{stamp}.txt")),
        "cam_K: 10 0 4 0 10 3 0 0 1\ncam_RT: 1 0 0 0\n",
    )
    .unwrap();
}

/// ROOT/testing/{y0613_1242 (frames 100, 101), x0609_1923 (frame 200)} and predictions.
/// - 100: truth = left half (x < 4), predicted exactly.
/// - 101: truth = rows y >= 3, predicted shifted down one row (y >= 4).
/// - 200: no traversable pixel at all; predicted traversable in column 0; its ground
///   truth is a `_labelTrainIds.png` with row 0 ignored (255).
fn dataset(name: &str) -> (PathBuf, PathBuf) {
    let root = scratch_dir(name);
    let pred = root.join("pred");
    std::fs::create_dir_all(&pred).unwrap();
    for (seq, stamps) in [
        ("y0613_1242", &["100", "101"][..]),
        ("x0609_1923", &["200"][..]),
    ] {
        let s = root.join("testing").join(seq);
        for d in ["image_data", "dense_depth", "calib", "gt_image"] {
            std::fs::create_dir_all(s.join(d)).unwrap();
        }
        for stamp in stamps {
            frame_files(&s, stamp);
        }
    }
    let gt = |seq: &str, f: &str| root.join("testing").join(seq).join("gt_image").join(f);
    paint_truth(&gt("y0613_1242", "100_fillcolor.png"), |x, _| x < 4);
    mask(&pred.join("100.png"), |x, _| x < 4);
    paint_truth(&gt("y0613_1242", "101_fillcolor.png"), |_, y| y >= 3);
    mask(&pred.join("101.png"), |_, y| y >= 4);
    GrayImage::from_fn(W, H, |_, y| Luma([if y == 0 { 255 } else { 0 }]))
        .save(gt("x0609_1923", "200_labelTrainIds.png"))
        .unwrap();
    mask(&pred.join("200.png"), |x, _| x == 0);
    (root, pred)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

#[test]
fn metrics_over_a_split_match_the_counts_by_hand() {
    let (root, pred) = dataset("eval-by-hand");
    let samples = dataset::list(&root, "testing", &Normals::Depth(Version::V3)).unwrap();
    let stamps: Vec<&str> = samples.iter().map(|s| s.stamp.as_str()).collect();
    assert_eq!(
        stamps,
        ["200", "100", "101"],
        "sorted by sequence, then name"
    );
    let groups = vec![
        ("known".to_string(), vec!["0613-1242".to_string()]), // tqt's scene form
        ("unknown".to_string(), vec!["x0609_1923".to_string()]),
    ];
    let mut done = Vec::new();
    let r = evaluate(
        "testing",
        &samples,
        Predictor::Files(pred.clone()),
        &groups,
        &mut |i| done.push(i),
    )
    .unwrap();
    assert_eq!(done, [1, 2, 3]);
    // known: frame 100 exact (24 traversable, 24 not); frame 101 truth rows 3..6 (24),
    // prediction rows 4..6 (16): 16 true positives, 8 missed, 24 true negatives.
    // Traversable: I = 24 + 16 = 40, L = 48, P = 40.  Non-traversable: I = 24 + 24 = 48,
    // L = 48, P = 56.
    let k = &r.groups[0];
    assert_eq!(
        (k.frames, k.sequences.clone()),
        (2, vec!["y0613_1242".to_string()])
    );
    let (t, n) = (k.scores.classes[1], k.scores.classes[0]);
    assert!(close(t.iou, 40.0 / 48.0) && close(t.precision, 1.0) && close(t.recall, 40.0 / 48.0));
    assert!(close(t.f1, 2.0 * (40.0 / 48.0) / (1.0 + 40.0 / 48.0)));
    assert!(close(n.iou, 48.0 / 56.0) && close(n.precision, 48.0 / 56.0) && close(n.recall, 1.0));
    assert!(close(k.scores.aacc, 88.0 / 96.0));
    assert!(close(k.scores.mean.iou, (40.0 / 48.0 + 48.0 / 56.0) / 2.0));
    // unknown: frame 200, row 0 ignored (8 pixels); 40 labelled non-traversable, of which
    // column 0 (5 pixels below row 0) predicted traversable. Traversable: I = 0, L = 0,
    // P = 5: IoU 0, precision 0, recall NaN. Non-traversable: I = 35, L = 40, P = 35.
    let u = &r.groups[1];
    assert_eq!((u.scores.pixels, u.scores.ignored), (40, 8));
    let (t, n) = (u.scores.classes[1], u.scores.classes[0]);
    assert!(close(t.iou, 0.0) && close(t.precision, 0.0) && t.recall.is_nan());
    assert!(close(n.iou, 35.0 / 40.0) && close(n.recall, 35.0 / 40.0));
    // mIoU over both classes (neither NaN); mAcc skips the traversable class's NaN.
    assert!(close(u.scores.mean.iou, 35.0 / 80.0));
    assert!(close(u.scores.mean.accuracy, 35.0 / 40.0));
    // all: the sum of both groups' matrices. Traversable I = 40, L = 48, P = 45;
    // non-traversable I = 83, L = 88, P = 91; 136 pixels labelled, 8 ignored.
    let a = &r.overall.scores;
    assert_eq!((r.overall.frames, a.pixels, a.ignored), (3, 136, 8));
    assert!(close(a.classes[1].iou, 40.0 / 53.0) && close(a.classes[0].iou, 83.0 / 96.0));
    assert!(close(a.aacc, 123.0 / 136.0));
    // The reports carry the same figures.
    let table = r.table();
    eprintln!("{table}");
    assert!(table.contains("known") && table.contains("83.33") && table.contains("nan"));
    assert!(r.markdown().contains("| unknown | 1 |"));
    let json: serde_json::Value = serde_json::from_str(&r.json()).unwrap();
    assert_eq!(json["overall"]["pixels"], 136);
    assert!(json["groups"][1]["classes"]["traversable"]["recall"].is_null());
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_perfect_prediction_scores_100_percent() {
    let (root, pred) = dataset("eval-perfect");
    // Predict exactly what frame 101's ground truth says.
    mask(&pred.join("101.png"), |_, y| y >= 3);
    let samples = dataset::list(&root, "testing", &Normals::Depth(Version::V3)).unwrap();
    let g = vec![("known".to_string(), vec!["y0613_1242".to_string()])];
    let r = evaluate("testing", &samples, Predictor::Files(pred), &g, &mut |_| {}).unwrap();
    let s = &r.groups[0].scores;
    for c in &s.classes {
        assert!(close(c.iou, 1.0) && close(c.f1, 1.0));
    }
    assert!(close(s.aacc, 1.0) && close(s.mean.iou, 1.0));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn network_predictions_saved_and_scored_from_disk_give_the_same_numbers() {
    let (root, _) = dataset("eval-network");
    let c = Config::tiny();
    let w = Weights::synthetic(&c, &network::specs(&c), 3);
    let samples = dataset::list(&root, "testing", &Normals::Depth(Version::V3)).unwrap();
    let saved = root.join("saved");
    std::fs::create_dir_all(&saved).unwrap();
    // The CPU reference: the same numbers whatever the adapter.
    let mut runner = Runner::new(&w, None);
    let net = evaluate(
        "testing",
        &samples,
        Predictor::Network {
            runner: &mut runner,
            save: Some(saved.clone()),
        },
        &[],
        &mut |_| {},
    )
    .unwrap();
    assert!(net.predictor.starts_with("cpu"));
    let files = evaluate(
        "testing",
        &samples,
        Predictor::Files(saved),
        &[],
        &mut |_| {},
    )
    .unwrap();
    // Debug text, because NaN (a class never predicted) is not equal to itself.
    assert_eq!(
        format!("{:?}", net.overall.scores),
        format!("{:?}", files.overall.scores)
    );
    assert_eq!(net.overall.frames, 3);
    std::fs::remove_dir_all(&root).unwrap();
}

/// The error of scoring the masks in `pred`.
fn scored_err(samples: &[dataset::Sample], pred: &Path) -> String {
    evaluate(
        "testing",
        samples,
        Predictor::Files(pred.to_path_buf()),
        &[],
        &mut |_| {},
    )
    .unwrap_err()
    .to_string()
}

#[test]
fn bad_layouts_are_errors_naming_the_file() {
    let normals = Normals::Depth(Version::V3);
    let err = |root: &Path| {
        dataset::list(root, "testing", &normals)
            .unwrap_err()
            .to_string()
    };
    // A frame without ground truth.
    let (root, pred) = dataset("eval-bad");
    let gt = root.join("testing/y0613_1242/gt_image/101_fillcolor.png");
    std::fs::remove_file(&gt).unwrap();
    let e = err(&root);
    assert!(
        e.contains("101_fillcolor.png") && e.contains("ground truth"),
        "{e}"
    );
    paint_truth(&gt, |_, _| true);
    // A missing calibration.
    let calib = root.join("testing/x0609_1923/calib/200.txt");
    std::fs::remove_file(&calib).unwrap();
    assert!(err(&root).contains("200.txt"));
    std::fs::write(&calib, "cam_K: nan 0 4 0 10 3 0 0 1\n").unwrap();
    // An unreadable calibration fails when its frame is read, naming the file.
    let samples = dataset::list(&root, "testing", &normals).unwrap();
    let e = samples[0].frame().unwrap_err().to_string();
    assert!(e.contains("200.txt") && e.contains("cam_K"), "{e}");
    // A prediction of another size than the ground truth.
    GrayImage::new(W + 1, H).save(pred.join("100.png")).unwrap();
    let e = scored_err(&samples, &pred);
    assert!(
        e.contains("100_fillcolor.png") && e.contains("8x6") && e.contains("9x6"),
        "{e}"
    );
    // A prediction that is not mono8, and one that is missing.
    RgbImage::new(W, H).save(pred.join("100.png")).unwrap();
    let e = scored_err(&samples, &pred);
    assert!(e.contains("100.png") && e.contains("mono8"), "{e}");
    std::fs::remove_file(pred.join("100.png")).unwrap();
    let e = scored_err(&samples, &pred);
    assert!(e.contains("100.png"), "{e}");
    // A group naming no sequence of the split.
    let g = vec![("ghost".to_string(), vec!["0101-0000".to_string()])];
    let e = check_groups("testing", &samples, &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("group `ghost`"), "{e}");
    // An empty split, a missing one, an unknown name.
    std::fs::create_dir_all(root.join("validation/empty_seq/image_data")).unwrap();
    let e = dataset::list(&root, "validation", &normals)
        .unwrap_err()
        .to_string();
    assert!(e.contains("validation") && e.contains("no frames"), "{e}");
    assert!(dataset::list(&root, "training", &normals)
        .unwrap_err()
        .to_string()
        .contains("training"));
    assert!(dataset::list(&root, "test", &normals)
        .unwrap_err()
        .to_string()
        .contains("training, validation, testing"));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn group_files_name_groups_of_sequences() {
    let p = Path::new("groups.txt");
    let g = dataset::parse_groups(
        "# ORFD scenes\nknown: y0613_1242 x0613_1627\n\nunknown: 0609-1923  # snow\n",
        p,
    )
    .unwrap();
    assert_eq!(g.len(), 2);
    assert_eq!(g[1], ("unknown".to_string(), vec!["0609-1923".to_string()]));
    for bad in ["known y0613_1242", "known:", "a: x\na: y", "# nothing\n"] {
        let e = dataset::parse_groups(bad, p).unwrap_err().to_string();
        assert!(e.contains("groups.txt"), "{bad}: {e}");
    }
}
