//! An evaluation's report: the summary table (stdout), Markdown and JSON.
//!
//! Columns, in ORFD's (OFF-Net's) order for the traversable class, then the means over
//! both classes as mmsegmentation prints them:
//! `Acc` (global pixel accuracy, = aAcc), `Pre`, `Rec`, `F1`, `IoU` (traversable), `mIoU`,
//! `mAcc`, `mF1`. Percentages, two decimals; `nan` where a figure is undefined.

use super::metrics::{ClassScores, Scores};
use super::{GroupScores, Report};

const HEADER: [&str; 10] = [
    "group", "frames", "Acc", "Pre", "Rec", "F1", "IoU", "mIoU", "mAcc", "mF1",
];

fn pct(v: f64) -> String {
    if v.is_nan() {
        "nan".to_string()
    } else {
        format!("{:.2}", 100.0 * v)
    }
}

fn row(g: &GroupScores) -> [String; 10] {
    let s = &g.scores;
    let t = s.classes[1];
    [
        g.name.clone(),
        g.frames.to_string(),
        pct(s.aacc),
        pct(t.precision),
        pct(t.recall),
        pct(t.f1),
        pct(t.iou),
        pct(s.mean.iou),
        pct(s.mean.accuracy),
        pct(s.mean.f1),
    ]
}

fn rows(r: &Report) -> Vec<[String; 10]> {
    r.groups.iter().chain([&r.overall]).map(row).collect()
}

impl Report {
    fn title(&self) -> String {
        // Three significant digits below 1 frame/s (a real-size frame on a CPU adapter).
        let digits = if self.fps < 1.0 { 3 } else { 2 };
        format!(
            "{} split, {} frames, {} ({:.digits$} frames/s)",
            self.split, self.overall.frames, self.predictor, self.fps
        )
    }

    /// The summary as an aligned text table, one row per group and one for all frames.
    pub fn table(&self) -> String {
        let rows = rows(self);
        let width: Vec<usize> = (0..HEADER.len())
            .map(|c| {
                rows.iter()
                    .map(|r| r[c].len())
                    .chain([HEADER[c].len()])
                    .max()
                    .unwrap_or(0)
            })
            .collect();
        let line = |cells: Vec<&str>| {
            let v: Vec<String> = cells
                .iter()
                .enumerate()
                .map(|(c, s)| match c {
                    0 => format!("{s:<w$}", w = width[c]),
                    _ => format!("{s:>w$}", w = width[c]),
                })
                .collect();
            v.join("  ")
        };
        let mut out = vec![self.title(), line(HEADER.to_vec())];
        out.extend(
            rows.iter()
                .map(|r| line(r.iter().map(String::as_str).collect())),
        );
        out.join("\n") + "\n"
    }

    /// The summary as a Markdown table.
    pub fn markdown(&self) -> String {
        let mut out = format!("**{}**\n\n| {} |\n|", self.title(), HEADER.join(" | "));
        out += &"---|".repeat(HEADER.len());
        out.push('\n');
        for r in rows(self) {
            out += &format!("| {} |\n", r.join(" | "));
        }
        out
    }

    /// Every figure, per group and per class, as JSON (NaN as null).
    pub fn json(&self) -> String {
        let v = serde_json::json!({
            "split": self.split,
            "predictor": self.predictor,
            "seconds": self.seconds,
            "fps": self.fps,
            "groups": self.groups.iter().map(group_json).collect::<Vec<_>>(),
            "overall": group_json(&self.overall),
        });
        serde_json::to_string_pretty(&v).expect("a JSON value serialises") + "\n"
    }
}

fn num(v: f64) -> serde_json::Value {
    serde_json::Number::from_f64(v).map_or(serde_json::Value::Null, Into::into)
}

fn class_json(c: &ClassScores) -> serde_json::Value {
    serde_json::json!({
        "iou": num(c.iou), "accuracy": num(c.accuracy), "precision": num(c.precision),
        "recall": num(c.recall), "f1": num(c.f1),
    })
}

fn group_json(g: &GroupScores) -> serde_json::Value {
    let s: &Scores = &g.scores;
    serde_json::json!({
        "name": g.name,
        "sequences": g.sequences,
        "frames": g.frames,
        "pixels": s.pixels,
        "ignored_pixels": s.ignored,
        "aAcc": num(s.aacc),
        "mean": class_json(&s.mean),
        "classes": {
            "non_traversable": class_json(&s.classes[0]),
            "traversable": class_json(&s.classes[1]),
        },
    })
}
