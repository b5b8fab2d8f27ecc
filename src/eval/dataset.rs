//! A split of a dataset in ORFD's layout, frame by frame, as ORFD's public loader
//! (chaytonmin/Off-Road-Freespace-Detection, `data/ORFD_dataset.py`) and the authors'
//! dataset class (zhihuazhao-bit/tqt, `mmseg/datasets/orfd.py`) read it:
//!
//! ```text
//! ROOT/{training,validation,testing}/<sequence>/
//!     image_data/<stamp>.png                 RGB frame (ORFD: glob 'image_data/*.png')
//!     dense_depth/<stamp>.png                uint16 metres x 256 (ORFD: depth / 256 for SNE)
//!     calib/<stamp>.txt                      `cam_K: fx 0 u0 0 fy v0 0 0 1`
//!     gt_image/<stamp>_fillcolor.png         traversable where blue > 200 (ORFD, and tqt's
//!                                            tools/convert_datasets/orfd.py), else 0
//!     gt_image/<stamp>_labelTrainIds.png     or tqt's converted labels: 0, 1, 255 ignored
//!     surface_normal_d2net_v3/<stamp>.png    tqt's precomputed uint16 normals (optional)
//! ```
//!
//! Frames are listed sorted by sequence, then by name. Sequence names match a group file
//! either as their folder name (`y0613_1242`) or as tqt writes scenes (`0613-1242`: the
//! folder name without its first letter, `_` as `-`).

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::eval::metrics::IGNORE;
use crate::io::{self, NormalFiles};
use crate::model::frame::Frame;
use crate::ops::d2nt::Version;

/// The split folders ORFD ships.
pub const SPLITS: [&str; 3] = ["training", "validation", "testing"];

/// Where a frame's normals come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Normals {
    /// From `dense_depth` and `calib` through the engine's own D2NT.
    Depth(Version),
    /// From a folder of 16-bit normal PNGs beside `image_data` (tqt: `surface_normal_d2net_v3`).
    Folder(String),
}

/// One frame's files.
#[derive(Clone, Debug)]
pub struct Sample {
    pub sequence: String,
    /// The file stem of the RGB frame (ORFD: a timestamp).
    pub stamp: String,
    pub rgb: PathBuf,
    pub truth: PathBuf,
    /// `dense_depth` and `calib` files, or the normal PNG.
    pub normals: NormalFiles,
}

fn io_err(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::Io(format!("{}: {what}", path.display()))
}

/// Sorted entries of `dir` (names only), or an error naming it.
fn entries(dir: &Path) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(|e| io_err(dir, e))?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|e| io_err(dir, e))?;
        v.push(e.file_name().to_string_lossy().into_owned());
    }
    v.sort();
    Ok(v)
}

/// An existing file, or an error naming it and the frame it belongs to.
fn existing(path: PathBuf, frame: &Path, what: &str) -> Result<PathBuf> {
    if path.is_file() {
        Ok(path)
    } else {
        Err(io_err(
            &path,
            format!("missing: the {what} of frame {}", frame.display()),
        ))
    }
}

/// Every frame of `split` under `root`; each file checked present. An unknown split, a
/// missing folder, an empty split or a frame lacking a file is an error naming it.
pub fn list(root: &Path, split: &str, normals: &Normals) -> Result<Vec<Sample>> {
    if !SPLITS.contains(&split) {
        return Err(Error::Config(format!(
            "split `{split}`: ORFD's splits are {}",
            SPLITS.join(", ")
        )));
    }
    let dir = root.join(split);
    if !dir.is_dir() {
        return Err(io_err(
            &dir,
            "no such split folder (ROOT/<split>/<sequence>/image_data/*.png)",
        ));
    }
    let mut out = Vec::new();
    for seq in entries(&dir)? {
        let sdir = dir.join(&seq);
        let images = sdir.join("image_data");
        if !images.is_dir() {
            continue; // not a sequence folder
        }
        for name in entries(&images)? {
            let Some(stamp) = name.strip_suffix(".png") else {
                continue;
            };
            let rgb = images.join(&name);
            let gt = sdir.join("gt_image");
            let fill = gt.join(format!("{stamp}_fillcolor.png"));
            let ids = gt.join(format!("{stamp}_labelTrainIds.png"));
            let truth = if ids.is_file() && !fill.is_file() {
                ids
            } else {
                existing(fill, &rgb, "ground truth")?
            };
            let normals = match normals {
                Normals::Depth(version) => NormalFiles::Depth {
                    depth: existing(sdir.join("dense_depth").join(&name), &rgb, "depth")?,
                    calib: existing(
                        sdir.join("calib").join(format!("{stamp}.txt")),
                        &rgb,
                        "calibration",
                    )?,
                    version: *version,
                },
                Normals::Folder(f) => {
                    NormalFiles::Png(existing(sdir.join(f).join(&name), &rgb, "normal map")?)
                }
            };
            out.push(Sample {
                sequence: seq.clone(),
                stamp: stamp.to_string(),
                rgb,
                truth,
                normals,
            });
        }
    }
    if out.is_empty() {
        return Err(io_err(
            &dir,
            "no frames (expected <sequence>/image_data/*.png)",
        ));
    }
    Ok(out)
}

impl Sample {
    /// The frame as the engine takes it.
    pub fn frame(&self) -> Result<Frame> {
        io::load_frame(&self.rgb, &self.normals)
    }

    /// Whether the sequence is `name` as a folder name or in tqt's scene form.
    pub fn in_sequence(&self, name: &str) -> bool {
        self.sequence == name
            || self
                .sequence
                .get(1..)
                .map(|s| s.replace('_', "-"))
                .as_deref()
                == Some(name)
    }
}

/// Ground-truth labels [H * W] (0 non-traversable, 1 traversable, [`IGNORE`]) and (H, W).
pub fn load_truth(path: &Path) -> Result<(Vec<u8>, (usize, usize))> {
    let img = io::open_image(path)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let labels = if path.to_string_lossy().ends_with("_labelTrainIds.png") {
        let g = img.to_luma8().into_raw();
        if let Some(v) = g.iter().find(|&&v| v > 1 && v != IGNORE) {
            return Err(io_err(
                path,
                format!("label {v}: train ids are 0, 1 or {IGNORE}"),
            ));
        }
        g
    } else {
        // ORFD: label[label_image[:, :, 2] > 200] = 1 after BGR to RGB, i.e. blue.
        img.to_rgb8()
            .pixels()
            .map(|p| u8::from(p[2] > 200))
            .collect()
    };
    Ok((labels, (h, w)))
}

/// A mono8 decision mask [H * W] as labels: traversable where the value is above 127
/// (masks are written 0 / 255).
pub fn load_mask(path: &Path) -> Result<(Vec<u8>, (usize, usize))> {
    let img = io::open_image(path)?;
    let image::DynamicImage::ImageLuma8(g) = img else {
        return Err(io_err(
            path,
            format!(
                "a prediction must be a mono8 PNG (0 / 255), got {:?}",
                img.color()
            ),
        ));
    };
    let (w, h) = (g.width() as usize, g.height() as usize);
    Ok((
        g.into_raw()
            .into_iter()
            .map(|v| u8::from(v > 127))
            .collect(),
        (h, w),
    ))
}

/// Named groups of sequences from a group file: one group per line, `name: seq seq ...`;
/// blank lines and `#` comments are skipped.
pub fn parse_groups(text: &str, path: &Path) -> Result<Vec<(String, Vec<String>)>> {
    let mut groups: Vec<(String, Vec<String>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let bad = |why: &str| io_err(path, format!("line {}: {why}: `{line}`", i + 1));
        let (name, seqs) = line
            .split_once(':')
            .ok_or_else(|| bad("expected `group: sequence sequence ...`"))?;
        let name = name.trim();
        let seqs: Vec<String> = seqs.split_whitespace().map(str::to_string).collect();
        if name.is_empty() || seqs.is_empty() {
            return Err(bad("a group needs a name and at least one sequence"));
        }
        if groups.iter().any(|(n, _)| n == name) {
            return Err(bad("group named twice"));
        }
        groups.push((name.to_string(), seqs));
    }
    if groups.is_empty() {
        return Err(io_err(path, "no groups (`group: sequence sequence ...`)"));
    }
    Ok(groups)
}
