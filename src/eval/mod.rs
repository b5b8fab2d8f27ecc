//! `otdrive eval`: the papers' metrics over a split of a dataset in ORFD's layout.
//!
//! - [`dataset`]: the layout, file names, depth scale and ground-truth rule, cited.
//! - [`metrics`]: one confusion matrix per split at the ground truth's resolution;
//!   mmsegmentation's IoU metrics and OFF-Net's traversable-class figures.
//! - [`report`]: the tables (stdout), JSON and Markdown.
//!
//! [`evaluate`] reads and decodes the next frames on a worker thread while the caller's
//! predictor (the network, or masks already on disk) works on the current one.

pub mod dataset;
pub mod metrics;
pub mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use crate::engine::Output;
use crate::error::{Error, Result};
use crate::io;
use crate::model::frame::Frame;
use crate::runner::Runner;
use dataset::Sample;
use metrics::{Confusion, Scores};

/// Classes scored: 0 non-traversable, 1 traversable.
pub const CLASSES: usize = 2;

/// Where predictions come from.
pub enum Predictor<'r, 'a> {
    /// The network; with `save`, each frame's decision mask is also written to
    /// `save/<stamp>.png` (mono8, 0 / 255), the form `--pred` scores.
    Network {
        runner: &'r mut Runner<'a>,
        save: Option<PathBuf>,
    },
    /// Masks on disk: `dir/<stamp>.png`, mono8, traversable where above 127.
    Files(PathBuf),
}

/// A group's scores over its frames.
#[derive(Clone, Debug)]
pub struct GroupScores {
    pub name: String,
    pub sequences: Vec<String>,
    pub frames: usize,
    pub scores: Scores,
}

/// What [`evaluate`] measured.
#[derive(Clone, Debug)]
pub struct Report {
    pub split: String,
    /// The executor (or `masks from DIR`).
    pub predictor: String,
    /// One per group of the group file, in its order.
    pub groups: Vec<GroupScores>,
    /// Every frame of the split.
    pub overall: GroupScores,
    /// Wall time of the loop and frames per second.
    pub seconds: f64,
    pub fps: f64,
}

/// What the worker thread hands over for one frame.
struct Loaded {
    truth: (Vec<u8>, (usize, usize)),
    input: Input,
}

enum Input {
    Frame(Frame),
    Mask((Vec<u8>, (usize, usize))),
}

/// The decision mask of a network output: 1 where traversable (channel 1 > channel 0).
pub fn decision(out: &Output) -> Vec<u8> {
    let n = out.prob.shape[1] * out.prob.shape[2];
    (0..n).map(|i| u8::from(out.traversable(i))).collect()
}

fn load(s: &Sample, masks: Option<&Path>) -> Result<Loaded> {
    let truth = dataset::load_truth(&s.truth)?;
    let input = match masks {
        Some(dir) => Input::Mask(dataset::load_mask(&dir.join(format!("{}.png", s.stamp)))?),
        None => Input::Frame(s.frame()?),
    };
    Ok(Loaded { truth, input })
}

/// Checks that every group names at least one sequence of `samples` (the whole split):
/// a group file with a typo is an error naming the group, not an empty row.
pub fn check_groups(
    split: &str,
    samples: &[Sample],
    groups: &[(String, Vec<String>)],
) -> Result<()> {
    for (name, seqs) in groups {
        if !samples
            .iter()
            .any(|s| seqs.iter().any(|q| s.in_sequence(q)))
        {
            return Err(Error::Config(format!(
                "group `{name}`: none of its sequences {seqs:?} is in the {split} split"
            )));
        }
    }
    Ok(())
}

/// Scores `samples` (one split, `split` names it) with `pred`; `groups` names groups of
/// sequences (see [`check_groups`]; a group may have no frame among `samples` when they
/// are a part of the split). `progress` is called after each frame with the count done. A frame that cannot be read or whose prediction and ground truth differ
/// in size is an error naming its file, and no report is made.
pub fn evaluate(
    split: &str,
    samples: &[Sample],
    mut pred: Predictor,
    groups: &[(String, Vec<String>)],
    progress: &mut dyn FnMut(usize),
) -> Result<Report> {
    let masks = match &pred {
        Predictor::Files(dir) => Some(dir.clone()),
        Predictor::Network { .. } => None,
    };
    let predictor = match &pred {
        Predictor::Files(dir) => format!("masks from {}", dir.display()),
        Predictor::Network { runner, .. } => runner.executor(),
    };
    let t0 = Instant::now();
    let mut by_sequence: BTreeMap<&str, Confusion> = BTreeMap::new();
    std::thread::scope(|scope| -> Result<()> {
        // Two frames decoded ahead: enough to hide PNG decoding behind a frame's GPU work.
        let (tx, rx) = mpsc::sync_channel(2);
        let masks = masks.as_deref();
        scope.spawn(move || {
            for s in samples {
                if tx.send(load(s, masks)).is_err() {
                    return; // the consumer stopped on an error
                }
            }
        });
        for (i, (s, loaded)) in samples.iter().zip(rx).enumerate() {
            let Loaded { truth, input } = loaded?;
            let (labels, size) = match input {
                Input::Mask(m) => m,
                Input::Frame(f) => {
                    let Predictor::Network { runner, save } = &mut pred else {
                        unreachable!("frames are decoded for the network only")
                    };
                    let (out, _) = runner.run(&f, false)?;
                    if let Some(dir) = save {
                        io::save_decision_png(&out, &dir.join(format!("{}.png", s.stamp)))?;
                    }
                    (decision(&out), (out.prob.shape[1], out.prob.shape[2]))
                }
            };
            if size != truth.1 {
                return Err(Error::Io(format!(
                    "{}: ground truth {}x{} but the prediction is {}x{} (frame {})",
                    s.truth.display(),
                    truth.1 .1,
                    truth.1 .0,
                    size.1,
                    size.0,
                    s.rgb.display()
                )));
            }
            by_sequence
                .entry(&s.sequence)
                .or_insert_with(|| Confusion::new(CLASSES))
                .add(&truth.0, &labels, &s.truth.display().to_string())?;
            progress(i + 1);
        }
        Ok(())
    })?;
    let seconds = t0.elapsed().as_secs_f64();
    let group = |name: &str, seqs: &[String]| {
        let mut m = Confusion::new(CLASSES);
        let mut frames = 0;
        let mut names = Vec::new();
        for s in samples {
            if seqs.iter().any(|q| s.in_sequence(q)) {
                frames += 1;
                if !names.contains(&s.sequence) {
                    names.push(s.sequence.clone());
                }
            }
        }
        for (seq, c) in &by_sequence {
            if names.iter().any(|n| n == seq) {
                m.merge(c);
            }
        }
        GroupScores {
            name: name.to_string(),
            sequences: names,
            frames,
            scores: m.scores(),
        }
    };
    let all: Vec<String> = by_sequence.keys().map(|s| s.to_string()).collect();
    Ok(Report {
        split: split.to_string(),
        predictor,
        groups: groups.iter().map(|(n, s)| group(n, s)).collect(),
        overall: group("all", &all),
        seconds,
        fps: samples.len() as f64 / seconds.max(1e-9),
    })
}

#[cfg(test)]
#[path = "eval_tests.rs"]
mod tests;
