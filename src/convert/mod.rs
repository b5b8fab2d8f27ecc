//! Checkpoints trained with the authors' PyTorch code (`zhihuazhao-bit/tqt`) to the
//! engine's weight file. The engine's names are tqt's state_dict keys, except where the
//! engine stores a tensor differently:
//!
//! - BatchNorm after the pyramid's convolutions (`patch_expand1/2.1`, `patch_merge1.1`,
//!   eval mode, eps 1e-5) is folded into the preceding conv (`.0`);
//! - `nn.MultiheadAttention`'s packed `attn.in_proj_{weight,bias}` is split into
//!   `q_proj`, `k_proj`, `v_proj`, and `attn.out_proj` becomes `out_proj`;
//! - `pos_embed` is resized bicubically to the engine's token grid when it differs
//!   (EVA02's pretraining table is 14x14);
//! - shapes are flattened where the engine's layout is 2-D (`cls_token`, `pos_embed`,
//!   `cached_prototypes`) and scalars become \[1].
//!
//! Values keep the checkpoint's precision; the weight file stores f16-exact tensors as
//! FP16 and derived ones (folded BN, a resized table) as F32 (see `Weights::save`).
//!
//! RoPE tables (`rope.freqs_*`) are recomputed by the engine, after checking that the
//! checkpoint's equal them; they and training-only keys are reported as ignored. Unknown,
//! missing and wrongly shaped keys are listed together in one error.

mod pickle;
pub mod pos_embed;
pub mod pth;
pub mod source;

use std::collections::BTreeSet;

pub use source::Source;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::network;
use crate::model::weights::Weights;
use crate::ops::rope::eva02_tables;
use crate::tensor::HostTensor;

/// The deploy-time buffers `switch_to_deploy()` creates.
const DEPLOY: [&str; 4] = [
    "cached_prototypes",
    "cached_weather_embs",
    "cached_light_embs",
    "cached_road_embs",
];

/// Source keys the inference path never reads: training-only parameters and modules.
const IGNORED_PREFIXES: [&str; 21] = [
    "text_encoder.",
    "reg_E0.",
    "identity_head.",
    "contexts_",
    "weather_prompt",
    "light_prompt",
    "road_prompt",
    "material_prompt",
    "weather_prototypes",
    "light_prototypes",
    "road_prototypes",
    "material_prototypes",
    "scene_prototypes",
    "learnable_class_prototypes",
    "cached_class_prototypes",
    "cached_material_embs",
    "backbone.fpn",
    "sne_backbone.fpn",
    "img_attn.",
    "sne_attn.",
    "decode_head.pixel_decoder_sne.",
];

/// Suffixes of buffers the engine recomputes or does not need.
const IGNORED_SUFFIXES: [&str; 3] = [".num_batches_tracked", "rope.freqs_cos", "rope.freqs_sin"];

fn ignored(key: &str) -> bool {
    IGNORED_PREFIXES.iter().any(|p| key.starts_with(p))
        || IGNORED_SUFFIXES.iter().any(|s| key.ends_with(s))
}

/// Why a source key the engine does not read is left out, for the converter's report.
pub fn ignore_reason(key: &str) -> &'static str {
    if key.contains("rope.freqs_") {
        "RoPE table: the engine computes its own, checked equal"
    } else {
        "training-only"
    }
}

/// The RoPE tables a checkpoint carries against the ones the engine computes for `c`:
/// a problem per table of another shape or with values off by more than bf16 rounding
/// (another grid or `pt_seq_len` than the config's).
fn check_rope(src: &Source, c: &Config, problems: &mut Problems) -> Result<()> {
    let b = &c.backbone;
    let (cos, sin) = eva02_tables(c.grid(), c.head_dim(), b.rope_pt_seq_len, b.rope_theta)?;
    for (k, t) in &src.tensors {
        let want = if k.ends_with("rope.freqs_cos") {
            &cos
        } else if k.ends_with("rope.freqs_sin") {
            &sin
        } else {
            continue;
        };
        if t.data.len() != want.data.len() {
            problems.shapes.push(format!(
                "{k} {:?}: the engine's RoPE table is {:?}",
                t.shape, want.shape
            ));
            continue;
        }
        let worst = t
            .data
            .iter()
            .zip(&want.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        if worst > 1e-2 {
            problems.shapes.push(format!(
                "{k}: differs from EVA02's table for a {g}x{g} grid, pt_seq_len {} (by up to {worst:.3})",
                b.rope_pt_seq_len,
                g = c.grid()
            ));
        }
    }
    Ok(())
}

/// One converted tensor, for `--report`.
#[derive(Clone, Debug)]
pub struct Row {
    pub engine: String,
    pub source: String,
    pub shape: Vec<usize>,
    pub dtype: String,
}

/// The result of a conversion.
#[derive(Debug)]
pub struct Converted {
    pub weights: Weights,
    pub rows: Vec<Row>,
    /// Source keys reported as ignored (training-only).
    pub ignored: Vec<String>,
}

/// What went wrong with the keys, all of it.
#[derive(Default)]
struct Problems {
    missing: Vec<String>,
    shapes: Vec<String>,
    unknown: Vec<String>,
}

/// BN folded into the conv before it: scale s = gamma / sqrt(var + 1e-5) per output
/// channel on `axis` of the weight (0 for Conv2d [out, in, k, k], 1 for ConvTranspose2d
/// [in, out, k, k]); bias' = (bias - mean) s + beta.
fn fold_bn(
    src: &Source,
    conv: &str,
    bn: &str,
    axis: usize,
    used: &mut BTreeSet<String>,
) -> Option<(HostTensor, HostTensor)> {
    let get = |k: String| src.tensors.get(&k).map(|t| (k, t));
    let (wk, w) = get(format!("{conv}.weight"))?;
    let (bk, b) = get(format!("{conv}.bias"))?;
    let parts: Vec<(String, &HostTensor)> = ["weight", "bias", "running_mean", "running_var"]
        .iter()
        .map(|p| get(format!("{bn}.{p}")))
        .collect::<Option<_>>()?;
    let c = w.shape.get(axis).copied()?;
    if parts.iter().any(|(_, t)| t.data.len() != c) || b.data.len() != c {
        return None;
    }
    let (gamma, beta, mean, var) = (
        &parts[0].1.data,
        &parts[1].1.data,
        &parts[2].1.data,
        &parts[3].1.data,
    );
    let s: Vec<f32> = (0..c).map(|i| gamma[i] / (var[i] + 1e-5).sqrt()).collect();
    let inner: usize = w.shape[axis + 1..].iter().product();
    let wd = w
        .data
        .iter()
        .enumerate()
        .map(|(i, v)| v * s[(i / inner) % c])
        .collect();
    let bd = (0..c)
        .map(|i| (b.data[i] - mean[i]) * s[i] + beta[i])
        .collect();
    used.extend([wk, bk]);
    used.extend(parts.into_iter().map(|(k, _)| k));
    Some((HostTensor::new(&w.shape, wd), HostTensor::new(&b.shape, bd)))
}

/// Where an engine tensor comes from, for names that are not a plain copy.
fn rename(name: &str) -> Option<(String, Option<usize>)> {
    for (i, p) in ["q_proj", "k_proj", "v_proj"].iter().enumerate() {
        for kind in ["weight", "bias"] {
            if let Some(base) = name.strip_suffix(&format!(".{p}.{kind}")) {
                if base.contains(".attentions.") && base.starts_with("decode_head.") {
                    return Some((format!("{base}.attn.in_proj_{kind}"), Some(i)));
                }
            }
        }
    }
    for kind in ["weight", "bias"] {
        if let Some(base) = name.strip_suffix(&format!(".out_proj.{kind}")) {
            if base.contains(".attentions.") && base.starts_with("decode_head.") {
                return Some((format!("{base}.attn.out_proj.{kind}"), None));
            }
        }
    }
    None
}

/// The config whose shapes the checkpoint has: `preset` when given, else the preset
/// matching the backbone's width and depth.
fn config_for(src: &Source, preset: Option<&str>) -> Result<Config> {
    if let Some(p) = preset {
        return Config::preset(p);
    }
    let width = src
        .tensors
        .get("backbone.patch_embed.proj.weight")
        .map(|t| t.shape[0])
        .ok_or_else(|| {
            Error::Config("no `backbone.patch_embed.proj.weight`: not a tqt checkpoint".into())
        })?;
    let depth = (0..)
        .take_while(|i| {
            src.tensors
                .contains_key(&format!("backbone.blocks.{i}.norm1.weight"))
        })
        .count();
    [Config::eva02_b16_512(), Config::tiny()]
        .into_iter()
        .find(|c| c.backbone.width == width && c.backbone.depth == depth)
        .ok_or_else(|| {
            Error::Config(format!(
                "no config preset has a backbone of width {width} and {depth} blocks; pass --config"
            ))
        })
}

/// Converts `src` to the engine's weights for `preset` (or the inferred preset).
pub fn convert(src: &Source, preset: Option<&str>) -> Result<Converted> {
    let c = config_for(src, preset)?;
    let missing_deploy: Vec<&str> = DEPLOY
        .iter()
        .copied()
        .filter(|k| !src.tensors.contains_key(*k))
        .collect();
    if !missing_deploy.is_empty() {
        return Err(Error::Config(format!(
            "the checkpoint lacks the deploy-time buffers {missing_deploy:?}: it was saved \
             before switch_to_deploy(). In the tqt code, build the model from its config, \
             load this checkpoint, call model.switch_to_deploy() (it encodes the prompts \
             with the text encoder once and caches the prototypes and attribute embeddings), \
             then save model.state_dict() and convert that file"
        )));
    }
    let mut used = BTreeSet::new();
    let mut problems = Problems::default();
    check_rope(src, &c, &mut problems)?;
    let mut map = std::collections::BTreeMap::new();
    let mut rows = Vec::new();
    let mut folded = std::collections::BTreeMap::new();
    for (block, axis) in [
        ("patch_expand1", 1),
        ("patch_expand2", 1),
        ("patch_merge1", 0),
    ] {
        match fold_bn(
            src,
            &format!("{block}.0"),
            &format!("{block}.1"),
            axis,
            &mut used,
        ) {
            Some((w, b)) => {
                folded.insert(
                    format!("{block}.0.weight"),
                    (w, format!("{block}.0.weight + {block}.1.*")),
                );
                folded.insert(
                    format!("{block}.0.bias"),
                    (b, format!("{block}.0.bias + {block}.1.*")),
                );
            }
            None => problems.missing.push(format!(
                "{block}.0 / {block}.1 (conv + BatchNorm, consistent channels)"
            )),
        }
    }
    for spec in network::specs(&c) {
        let want: usize = spec.shape.iter().product();
        let (tensor, key) = if let Some((t, k)) = folded.remove(&spec.name) {
            (t, k)
        } else if let Some((key, part)) = rename(&spec.name) {
            let Some(t) = src.tensors.get(&key) else {
                problems.missing.push(key);
                continue;
            };
            used.insert(key.clone());
            match part {
                Some(i) if t.data.len() == 3 * want => (
                    HostTensor::new(&spec.shape, t.data[i * want..][..want].to_vec()),
                    format!("{key}[{i}/3]"),
                ),
                Some(_) => {
                    problems.shapes.push(format!(
                        "{key} {:?}: expected 3 x {:?}",
                        t.shape, spec.shape
                    ));
                    continue;
                }
                None => (t.clone(), key),
            }
        } else {
            let Some(t) = src.tensors.get(&spec.name) else {
                problems.missing.push(spec.name.clone());
                continue;
            };
            used.insert(spec.name.clone());
            if spec.name.ends_with("pos_embed") {
                match pos_embed::resize_pos_embed(t, c.grid(), &spec.name) {
                    Ok(r) => (r, spec.name.clone()),
                    Err(e) => {
                        problems.shapes.push(e.to_string());
                        continue;
                    }
                }
            } else {
                (t.clone(), spec.name.clone())
            }
        };
        if tensor.data.len() != want {
            problems.shapes.push(format!(
                "{key} {:?}: the engine needs {:?}",
                tensor.shape, spec.shape
            ));
            continue;
        }
        let dtype = src
            .dtypes
            .get(key.split(['[', ' ']).next().unwrap_or(&key))
            .cloned()
            .unwrap_or_default();
        rows.push(Row {
            engine: spec.name.clone(),
            source: key,
            shape: spec.shape.clone(),
            dtype,
        });
        // Kept at the source's precision: Weights::save stores f16-exact tensors as FP16 and
        // derived ones (folded BN, a resized table) as F32; the GPU rounds at upload.
        map.insert(spec.name, HostTensor::new(&spec.shape, tensor.data));
    }
    let mut ignored_keys = Vec::new();
    for k in src.tensors.keys() {
        if used.contains(k) {
            continue;
        }
        if ignored(k) {
            ignored_keys.push(k.clone());
        } else {
            problems.unknown.push(k.clone());
        }
    }
    if !(problems.missing.is_empty() && problems.shapes.is_empty() && problems.unknown.is_empty()) {
        let list = |what: &str, v: &[String]| {
            if v.is_empty() {
                String::new()
            } else {
                format!("\n  {what} ({}):\n    {}", v.len(), v.join("\n    "))
            }
        };
        return Err(Error::Config(format!(
            "checkpoint does not fit config `{}`:{}{}{}",
            c.name,
            list("missing", &problems.missing),
            list("wrong shape", &problems.shapes),
            list("unknown", &problems.unknown)
        )));
    }
    Ok(Converted {
        weights: Weights::from_map(c, map),
        rows,
        ignored: ignored_keys,
    })
}

#[cfg(test)]
#[path = "tests.rs"]
mod tests;
