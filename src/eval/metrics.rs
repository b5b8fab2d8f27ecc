//! Segmentation metrics as the papers report them, from one confusion matrix accumulated
//! over a whole split at the ground truth's resolution.
//!
//! - Per class c, with I = pixels labelled c and predicted c, L = pixels labelled c,
//!   P = pixels predicted c (ignored pixels counted in neither):
//!   IoU = I / (L + P - I), accuracy = recall = I / L, precision = I / P,
//!   F1 = 2 precision recall / (precision + recall).
//!   A ratio with a zero denominator is NaN, and means skip NaN (`nanmean`), as
//!   mmsegmentation's `IoUMetric` does (summed intersections and unions over the split,
//!   then `np.nanmean`; aAcc = sum I / sum L; ignore index 255).
//! - OFF-Net's figures (ORFD's `util.getScores`) are the traversable class's precision,
//!   recall, F-score and IoU, with the global accuracy, which equals aAcc.

use crate::error::{Error, Result};

/// The label that is neither class: not counted (mmsegmentation's `ignore_index`).
pub const IGNORE: u8 = 255;

/// Pixel counts by (ground truth, prediction) over `classes` classes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Confusion {
    classes: usize,
    /// [truth * classes + prediction].
    counts: Vec<u64>,
    /// Pixels whose ground truth is [`IGNORE`].
    ignored: u64,
}

/// One class's scores; NaN where the class is absent from both maps (or, for precision,
/// never predicted; for accuracy and recall, never labelled).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassScores {
    pub iou: f64,
    pub accuracy: f64,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
}

/// A split's (or a group's) scores.
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    /// Per class, in class order (0 non-traversable, 1 traversable).
    pub classes: Vec<ClassScores>,
    /// All pixels right over all labelled pixels.
    pub aacc: f64,
    /// `nanmean` of the per-class figures.
    pub mean: ClassScores,
    /// Labelled pixels counted, and ignored ones.
    pub pixels: u64,
    pub ignored: u64,
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 {
        f64::NAN
    } else {
        a as f64 / b as f64
    }
}

/// F1 from precision and recall; NaN when either is, 0 when both are 0.
fn f1(p: f64, r: f64) -> f64 {
    if p + r == 0.0 {
        0.0
    } else {
        2.0 * p * r / (p + r)
    }
}

/// Mean over the values that are not NaN; NaN if all are.
pub fn nanmean(v: impl IntoIterator<Item = f64>) -> f64 {
    let (s, n) = v
        .into_iter()
        .filter(|x| !x.is_nan())
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

impl Confusion {
    pub fn new(classes: usize) -> Self {
        Confusion {
            classes,
            counts: vec![0; classes * classes],
            ignored: 0,
        }
    }

    /// Adds one frame: `truth` and `pred` are labels per pixel, row-major, of one size.
    /// A ground-truth label other than a class or [`IGNORE`], or a prediction other than
    /// a class, is an error naming it (`what` names the frame).
    pub fn add(&mut self, truth: &[u8], pred: &[u8], what: &str) -> Result<()> {
        if truth.len() != pred.len() {
            return Err(Error::Config(format!(
                "{what}: {} ground-truth pixels but {} predicted",
                truth.len(),
                pred.len()
            )));
        }
        let k = self.classes;
        let mut local = vec![0u64; k * k];
        let mut ignored = 0;
        for (&t, &p) in truth.iter().zip(pred) {
            if t == IGNORE {
                ignored += 1;
                continue;
            }
            let (t, p) = (t as usize, p as usize);
            if t >= k || p >= k {
                return Err(Error::Config(format!(
                    "{what}: label {t} or prediction {p} is not one of {k} classes (or {IGNORE})"
                )));
            }
            local[t * k + p] += 1;
        }
        for (c, l) in self.counts.iter_mut().zip(local) {
            *c += l;
        }
        self.ignored += ignored;
        Ok(())
    }

    /// Adds another matrix's counts (a group's frames to the whole split's).
    pub fn merge(&mut self, other: &Confusion) {
        assert_eq!(self.classes, other.classes, "matrices of one class count");
        for (c, o) in self.counts.iter_mut().zip(&other.counts) {
            *c += o;
        }
        self.ignored += other.ignored;
    }

    /// Pixels labelled `truth` and predicted `pred`.
    pub fn count(&self, truth: usize, pred: usize) -> u64 {
        self.counts[truth * self.classes + pred]
    }

    /// The scores of the pixels counted so far.
    pub fn scores(&self) -> Scores {
        let k = self.classes;
        let label = |c: usize| (0..k).map(|p| self.count(c, p)).sum::<u64>();
        let predicted = |c: usize| (0..k).map(|t| self.count(t, c)).sum::<u64>();
        let classes: Vec<ClassScores> = (0..k)
            .map(|c| {
                let (i, l, p) = (self.count(c, c), label(c), predicted(c));
                let (precision, recall) = (ratio(i, p), ratio(i, l));
                ClassScores {
                    iou: ratio(i, l + p - i),
                    accuracy: recall,
                    precision,
                    recall,
                    f1: f1(precision, recall),
                }
            })
            .collect();
        let mean = |f: fn(&ClassScores) -> f64| nanmean(classes.iter().map(f));
        let pixels: u64 = self.counts.iter().sum();
        let right: u64 = (0..k).map(|c| self.count(c, c)).sum();
        Scores {
            aacc: ratio(right, pixels),
            mean: ClassScores {
                iou: mean(|s| s.iou),
                accuracy: mean(|s| s.accuracy),
                precision: mean(|s| s.precision),
                recall: mean(|s| s.recall),
                f1: mean(|s| s.f1),
            },
            classes,
            pixels,
            ignored: self.ignored,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a.is_nan() && b.is_nan()) || (a - b).abs() < 1e-12
    }

    #[test]
    fn counts_by_truth_then_prediction_and_skip_the_ignore_index() {
        let mut m = Confusion::new(2);
        // truth: 0 0 1 1 255 1; pred: 0 1 1 1 0 0
        m.add(&[0, 0, 1, 1, IGNORE, 1], &[0, 1, 1, 1, 0, 0], "f")
            .unwrap();
        assert_eq!(
            [m.count(0, 0), m.count(0, 1), m.count(1, 0), m.count(1, 1)],
            [1, 1, 1, 2]
        );
        let s = m.scores();
        assert_eq!((s.pixels, s.ignored), (5, 1));
        // Class 1: I = 2, L = 3, P = 3: IoU 2 / 4, precision = recall = 2 / 3.
        let t = s.classes[1];
        assert!(close(t.iou, 0.5) && close(t.precision, 2.0 / 3.0) && close(t.recall, 2.0 / 3.0));
        assert!(close(t.f1, 2.0 / 3.0));
        // Class 0: I = 1, L = 2, P = 2: IoU 1 / 3, precision = recall = 1 / 2.
        let n = s.classes[0];
        assert!(close(n.iou, 1.0 / 3.0) && close(n.accuracy, 0.5) && close(n.f1, 0.5));
        assert!(close(s.aacc, 3.0 / 5.0));
        assert!(close(s.mean.iou, (0.5 + 1.0 / 3.0) / 2.0));
    }

    #[test]
    fn a_class_absent_from_both_maps_is_nan_and_left_out_of_the_means() {
        let mut m = Confusion::new(2);
        m.add(&[1, 1, 1], &[1, 1, 1], "all traversable").unwrap();
        let s = m.scores();
        assert!(s.classes[0].iou.is_nan() && s.classes[0].precision.is_nan());
        assert!(close(s.classes[1].iou, 1.0));
        assert!(close(s.mean.iou, 1.0) && close(s.aacc, 1.0));
        // Predicted but never labelled: IoU 0 and precision 0, recall NaN (and F1 with it).
        let mut m = Confusion::new(2);
        m.add(&[1, 1], &[0, 1], "one miss").unwrap();
        let n = m.scores().classes[0];
        assert!(close(n.iou, 0.0) && close(n.precision, 0.0) && n.recall.is_nan());
        assert!(n.f1.is_nan());
        assert!(nanmean([f64::NAN, f64::NAN]).is_nan());
    }

    #[test]
    fn frames_summed_before_dividing_equal_one_big_frame() {
        let (t1, p1) = ([0u8, 1, 1, 0], [0u8, 1, 0, 0]);
        let (t2, p2) = ([1u8, 1, 0], [1u8, 0, 1]);
        let mut a = Confusion::new(2);
        a.add(&t1, &p1, "1").unwrap();
        let mut b = Confusion::new(2);
        b.add(&t2, &p2, "2").unwrap();
        a.merge(&b);
        let mut whole = Confusion::new(2);
        let t: Vec<u8> = t1.iter().chain(&t2).copied().collect();
        let p: Vec<u8> = p1.iter().chain(&p2).copied().collect();
        whole.add(&t, &p, "whole").unwrap();
        assert_eq!(a, whole);
    }

    #[test]
    fn bad_labels_and_sizes_are_errors_naming_the_frame() {
        let mut m = Confusion::new(2);
        let e = m
            .add(&[0, 3], &[0, 1], "seq/17.png")
            .unwrap_err()
            .to_string();
        assert!(e.contains("seq/17.png") && e.contains("label 3"), "{e}");
        let e = m.add(&[0], &[0, 1], "seq/18.png").unwrap_err().to_string();
        assert!(
            e.contains("seq/18.png") && e.contains("1 ground-truth"),
            "{e}"
        );
        assert_eq!(m, Confusion::new(2), "a refused frame adds nothing");
    }
}
