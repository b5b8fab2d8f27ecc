//! The authors' own forward pass at real size (`../shared/golden`, or the folder named by
//! `OTDRIVE_AUTHORS_GOLDEN`): its checkpoint regenerated with its numpy script, converted
//! with `otdrive-convert`, its two PNGs as the frame, and every recorded tensor
//! mapped to the engine's dump names (the folder's README table).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::config::Config;
use crate::convert::{convert, Source};
use crate::io;
use crate::model::dump;
use crate::model::frame::{Frame, NormalSource};
use crate::model::pixel_decoder::level_sizes;
use crate::model::weights::Weights;
use crate::ops::resize::{resize_ref, Mode};
use crate::tensor::HostTensor;
use crate::testing::{scratch_dir, stats};

/// The golden folder, if present.
pub fn find() -> Option<PathBuf> {
    let p = std::env::var_os("OTDRIVE_AUTHORS_GOLDEN")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden"));
    p.join("make_weights.py").exists().then_some(p)
}

/// `otdrive-convert` beside this test binary (`cargo test` builds it for the CLI tests in
/// the same run), if it is there.
fn convert_binary() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let bin = exe
        .parent()?
        .parent()?
        .join(format!("otdrive-convert{}", std::env::consts::EXE_SUFFIX));
    bin.exists().then_some(bin)
}

/// Regenerates the checkpoint in a temporary folder (about 865 MB, removed after
/// reading), converts it with `otdrive-convert` (or, where the binary was not built, as
/// with `cargo test --lib`, with the library code it runs) and returns the engine's
/// weights.
pub fn weights(dir: &Path) -> Weights {
    let tmp = scratch_dir("golden");
    let ckpt = tmp.join("tqt.safetensors");
    // OTDRIVE_PYTHON names an interpreter with numpy where `python3` on PATH has none.
    let python = std::env::var_os("OTDRIVE_PYTHON").unwrap_or_else(|| "python3".into());
    let status = std::process::Command::new(&python)
        .arg(dir.join("make_weights.py"))
        .arg(&ckpt)
        .status()
        .unwrap_or_else(|e| panic!("running {python:?} (with numpy) for make_weights.py: {e}"));
    assert!(
        status.success(),
        "make_weights.py failed under {python:?} (set OTDRIVE_PYTHON to a python3 with numpy)"
    );
    let weights = match convert_binary() {
        Some(bin) => {
            let out = tmp.join("engine.safetensors");
            let run = std::process::Command::new(&bin)
                .arg(&ckpt)
                .arg("-o")
                .arg(&out)
                .output()
                .expect("running otdrive-convert");
            let log = String::from_utf8_lossy(&run.stderr);
            assert!(run.status.success(), "{} failed:\n{log}", bin.display());
            let summary = log.lines().rev().nth(1).unwrap_or_default();
            eprintln!(
                "golden checkpoint converted by {}: {summary}",
                bin.display()
            );
            Weights::load(&out)
        }
        None => {
            let conv = convert(&Source::read(&ckpt).unwrap(), None).unwrap();
            eprintln!(
                "golden checkpoint converted by the library (no otdrive-convert binary built): {} tensors, {} ignored",
                conv.rows.len(),
                conv.ignored.len()
            );
            Ok(conv.weights)
        }
    };
    std::fs::remove_dir_all(&tmp).unwrap();
    weights.unwrap()
}

/// The recorded inputs as a frame: `rgb.png` and the 16-bit `normal.png`, 512x512.
pub fn frame(dir: &Path) -> Frame {
    Frame {
        rgb: io::load_rgb(&dir.join("rgb.png")).unwrap(),
        normal: NormalSource::Png(io::load_normal_png(&dir.join("normal.png")).unwrap()),
    }
}

/// How a golden tensor is cut from a dump.
enum View {
    /// The same values.
    Same,
    /// The first `rows` rows of a [C, H, W] map.
    Rows(usize),
    /// The first `c` channels of a [C, H, W] map.
    Channels(usize),
    /// The first `c` columns of tokens [G * G, C], as [c, G, G].
    TokenChannels(usize),
}

/// (golden name, dump name, view), after the golden folder's README.
fn mapping() -> Vec<(String, String, View)> {
    let mut m: Vec<(String, String, View)> = Vec::new();
    let mut add = |g: &str, d: &str, v: View| m.push((g.to_string(), d.to_string(), v));
    add("input.rgb@r32", "input.rgb", View::Rows(32));
    add("input.sne@r32", "input.normal", View::Rows(32));
    for b in ["rgb", "sne"] {
        add(&format!("{b}.cls"), &format!("{b}.cls"), View::Same);
        add(
            &format!("{b}.patch_emb@c16"),
            &format!("{b}.tokens"),
            View::TokenChannels(16),
        );
        add(
            &format!("{b}.block7@c16"),
            &format!("{b}.block7"),
            View::TokenChannels(16),
        );
        add(
            &format!("{b}.pyr.l1@c16"),
            &format!("{b}.p2"),
            View::Channels(16),
        );
        add(
            &format!("{b}.pyr.l3@c16"),
            &format!("{b}.p4"),
            View::Channels(16),
        );
    }
    add("rgb.pyr.l0@c16", "rgb.p1", View::Channels(16));
    for a in ["weather", "light", "road"] {
        add(&format!("sag.{a}.probs"), &format!("sag.{a}"), View::Same);
    }
    add("sag.joint_probs", "sag.joint", View::Same);
    add("text.anchor_sag", "sag.anchor", View::Same);
    add("text.anchor_after_cd", "text.refined", View::Same);
    add("score.img", "score.rgb", View::Same);
    add("score.sne", "score.sne", View::Same);
    for l in 1..=3 {
        let e = l + 1;
        add(
            &format!("ot.l{l}.img.nu"),
            &format!("ot.l{e}.nu"),
            View::Same,
        );
        add(
            &format!("ot.l{l}.img.pi_norm"),
            &format!("ot.l{e}.plan_rgb"),
            View::Same,
        );
        add(
            &format!("ot.l{l}.sne.pi_norm"),
            &format!("ot.l{e}.plan_sne"),
            View::Same,
        );
        add(
            &format!("ot.l{l}.fused@c16"),
            &format!("ot.l{e}.fused"),
            View::Channels(16),
        );
    }
    add(
        "pd.mask_features@c16",
        "pixel.mask_features",
        View::Channels(16),
    );
    for i in 0..3 {
        add(
            &format!("pd.memory.l{i}@c16"),
            &format!("pixel.memory.{i}"),
            View::Channels(16),
        );
    }
    for i in 0..10 {
        add(
            &format!("dec.layer{i}.cls"),
            &format!("dec.{i}.class"),
            View::Same,
        );
        add(
            &format!("dec.layer{i}.mask"),
            &format!("dec.{i}.mask"),
            View::Same,
        );
    }
    add("seg.logits_128", "seg.logits128", View::Same);
    add("seg.logits_out", "seg.prob", View::Same);
    m
}

fn cut(t: &HostTensor, v: &View) -> Vec<f32> {
    match *v {
        View::Same => t.data.clone(),
        View::Rows(r) => {
            let (c, h, w) = (t.shape[0], t.shape[1], t.shape[2]);
            (0..c)
                .flat_map(|ch| t.data[ch * h * w..][..r * w].to_vec())
                .collect()
        }
        View::Channels(c) => {
            let plane = t.shape[1] * t.shape[2];
            t.data[..c * plane].to_vec()
        }
        View::TokenChannels(c) => {
            let (n, width) = (t.shape[0], t.shape[1]);
            (0..c)
                .flat_map(|ch| (0..n).map(move |i| (i, ch)))
                .map(|(i, ch)| t.data[i * width + ch])
                .collect()
        }
    }
}

/// Attention-mask entries (sigmoid < 0.5 after resizing prediction i to the level that
/// layer i reads) that differ between two runs' `dec.{i}.mask` dumps, per layer.
pub fn flipped_mask_entries(
    c: &Config,
    a: &BTreeMap<String, HostTensor>,
    b: &BTreeMap<String, HostTensor>,
) -> Vec<usize> {
    let sizes = level_sizes(c);
    (0..c.decode.decoder_layers)
        .map(|i| {
            let name = format!("dec.{i}.mask");
            let size = sizes[i % 3];
            let x = resize_ref(&a[&name], size, Mode::Bilinear);
            let y = resize_ref(&b[&name], size, Mode::Bilinear);
            x.data
                .iter()
                .zip(&y.data)
                .filter(|(p, q)| (**p < 0.0) != (**q < 0.0))
                .count()
        })
        .collect()
}

/// Worst figures against the golden.
pub struct GoldenWorst {
    pub rel_l2: (f64, String),
    pub final_abs: f64,
    pub agreement: f64,
    /// Attention-mask entries (sigmoid < 0.5 at the level each layer reads) that differ
    /// from the authors' run, per decoder layer.
    pub flips: Vec<usize>,
}

/// Share of pixels whose traversable decision must agree with the authors' final maps.
pub const MIN_AGREEMENT: f64 = 0.999;

/// Max-abs bound of the output maps (`seg.logits128`, `seg.prob`) of the CPU reference
/// against the authors' f32 run: issue 5's 1e-4.
pub const MAP_F32: f64 = 1e-4;

/// Max-abs bound of the GPU plan's output maps, the 128x128 semantic map and the final
/// map at the frame's size alike: issue 10's 5e-3. Measured (precision_tests, default):
/// 128 map 3.4e-3 on Mesa 22.3, 4.6e-3 and 4.4e-3 on Mesa 26.1 (plain, cooperative);
/// final map 2.7e-3, 3.6e-3, 3.6e-3.
pub const MAP_F16: f64 = 5e-3;

/// Compares `dumps` with the golden tensors; asserts rel-L2 <= `rel` per tensor, the
/// output maps within `abs` and their argmax agreeing on [`MIN_AGREEMENT`] (decoder
/// tensors after a flipped mask entry are reported, not bounded; the maps' bounds hold
/// regardless).
pub fn compare(
    c: &Config,
    dir: &Path,
    dumps: &BTreeMap<String, HostTensor>,
    rel: f64,
    abs: f64,
    who: &str,
) -> GoldenWorst {
    let golden = dump::read(&dir.join("golden.safetensors")).unwrap();
    // The golden masks under the dump names, for the flip count.
    let masks: BTreeMap<String, HostTensor> = (0..c.decode.decoder_layers)
        .map(|i| {
            let name = format!("dec.{i}.mask");
            let g = &golden[&format!("dec.layer{i}.mask")];
            (
                name.clone(),
                HostTensor::new(&dumps[&name].shape, g.data.clone()),
            )
        })
        .collect();
    let flips = flipped_mask_entries(c, dumps, &masks);
    let first_flip = flips.iter().position(|&f| f > 0);
    let mut w = GoldenWorst {
        rel_l2: (0.0, String::new()),
        final_abs: 0.0,
        agreement: 1.0,
        flips,
    };
    for (gname, dname, view) in mapping() {
        let g = golden
            .get(&gname)
            .unwrap_or_else(|| panic!("golden lacks `{gname}`"));
        let d = dumps
            .get(&dname)
            .unwrap_or_else(|| panic!("{who}: no dump `{dname}`"));
        let got = cut(d, &view);
        assert_eq!(got.len(), g.data.len(), "{gname} vs {dname}: sizes");
        let s = stats(&got, &g.data);
        assert_eq!(s.non_finite, 0, "{who} {dname}: non-finite");
        let after_flip = matches!((dname.strip_prefix("dec.").and_then(|r| r.split('.').next()?.parse::<usize>().ok()), first_flip), (Some(i), Some(f)) if i > f);
        if dname.starts_with("seg.") {
            let n = got.len() / 2;
            let agree = (0..n)
                .filter(|&i| (got[n + i] > got[i]) == (g.data[n + i] > g.data[i]))
                .count() as f64
                / n as f64;
            eprintln!(
                "{who} {dname} vs {gname}: max_abs {:.2e} (tol {abs:.0e}), argmax agreement {:.3}%",
                s.max_abs,
                100.0 * agree
            );
            assert!(
                s.max_abs <= abs,
                "{who} {dname}: max_abs {:.3e} > {abs:.0e}",
                s.max_abs
            );
            // Issue 10: the traversable decision itself; the golden's smallest final
            // margin is 1e-3 (margins.json), so a pixel flips only where an error reaches it.
            assert!(
                agree >= MIN_AGREEMENT,
                "{who} {dname}: argmax agreement {:.3}% < {:.1}%",
                100.0 * agree,
                100.0 * MIN_AGREEMENT
            );
            w.final_abs = w.final_abs.max(s.max_abs);
            w.agreement = w.agreement.min(agree);
        } else {
            eprintln!(
                "{who} {dname} vs {gname}: rel_l2 {:.2e} (tol {rel:.0e}{}), max_abs {:.2e}",
                s.rel_l2,
                if after_flip {
                    ", after a flip: reported"
                } else {
                    ""
                },
                s.max_abs
            );
            if !after_flip {
                assert!(
                    s.rel_l2 <= rel,
                    "{who} {dname} vs {gname}: rel_l2 {:.3e} > {rel:.0e}",
                    s.rel_l2
                );
                if s.rel_l2 > w.rel_l2.0 {
                    w.rel_l2 = (s.rel_l2, dname.clone());
                }
            }
        }
    }
    eprintln!(
        "{who} vs the authors' golden: worst rel-L2 {:.2e} ({}), final map max-abs {:.2e}, argmax agreement {:.3}%, flipped mask entries per layer {:?}",
        w.rel_l2.0, w.rel_l2.1, w.final_abs, 100.0 * w.agreement, w.flips
    );
    w
}
