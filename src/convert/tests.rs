use std::collections::BTreeMap;

use safetensors::tensor::{Dtype, TensorView};

use super::*;
use crate::model::network;

/// A tqt-style state_dict for the tiny config made from the engine's synthetic weights,
/// inverting every rule: packed in_proj, `attn.out_proj`, conv + BN, a 5x5 pos_embed
/// table, 3-D cls/prototypes, scalar temperatures, plus training-only keys.
fn tqt_state_dict() -> (Weights, BTreeMap<String, HostTensor>) {
    let c = Config::tiny();
    let w = Weights::synthetic(&c, &network::specs(&c), 11);
    let mut sd = BTreeMap::new();
    let mut packs: BTreeMap<String, [Option<HostTensor>; 3]> = BTreeMap::new();
    for (name, t) in w.tensors() {
        if let Some((key, part)) = rename(name) {
            match part {
                Some(i) => packs.entry(key).or_default()[i] = Some(t.clone()),
                None => {
                    sd.insert(key, t.clone());
                }
            }
            continue;
        }
        let t = match name.as_str() {
            "backbone.cls_token" | "sne_backbone.cls_token" => {
                HostTensor::new(&[1, 1, t.shape[1]], t.data.clone())
            }
            "cached_prototypes" => HostTensor::new(&[24, 2, t.shape[1] / 2], t.data.clone()),
            "tau" | "ot_score_prior_temperature" => HostTensor::new(&[], t.data.clone()),
            n if n.ends_with("pos_embed") => {
                // A 5x5 table whose resize the test checks against the resize itself.
                let d = t.shape[1];
                HostTensor::new(&[1, 26, d], t.data[..26 * d].to_vec())
            }
            _ => t.clone(),
        };
        sd.insert(name.clone(), t);
    }
    for (key, parts) in packs {
        let mut data = Vec::new();
        let mut rows = 0;
        for p in parts {
            let p = p.expect("q, k and v");
            rows += p.shape[0];
            data.extend(p.data);
        }
        let shape = if key.ends_with("bias") {
            vec![rows]
        } else {
            vec![rows, data.len() / rows]
        };
        sd.insert(key, HostTensor::new(&shape, data));
    }
    // BN of gain 2, mean 1, variance 1 on every channel (all f16-exact).
    for block in ["patch_expand1", "patch_expand2", "patch_merge1"] {
        let n = sd[&format!("{block}.0.bias")].data.len();
        for (p, v) in [
            ("weight", 2.0),
            ("bias", 0.0),
            ("running_mean", 1.0),
            ("running_var", 1.0),
        ] {
            sd.insert(format!("{block}.1.{p}"), HostTensor::new(&[n], vec![v; n]));
        }
    }
    sd.insert(
        "text_encoder.token_embedding.weight".into(),
        HostTensor::new(&[4, 2], vec![0.0; 8]),
    );
    let (cos, _) = eva02_tables(c.grid(), c.head_dim(), 16.0, 10000.0).unwrap();
    sd.insert("backbone.rope.freqs_cos".into(), cos);
    (w, sd)
}

fn source(sd: &BTreeMap<String, HostTensor>) -> Source {
    Source {
        dtypes: sd.keys().map(|k| (k.clone(), "F32".to_string())).collect(),
        tensors: sd.clone(),
    }
}

#[test]
fn every_rule_inverts_to_the_engine_weights() {
    let (w, sd) = tqt_state_dict();
    let out = convert(&source(&sd), None).unwrap();
    assert_eq!(
        out.weights.config.as_ref().unwrap().name,
        "tiny",
        "config inferred from shapes"
    );
    let g = out.weights.tensors();
    for (name, t) in w.tensors() {
        let got = &g[name];
        assert_eq!(got.shape, t.shape, "{name}");
        if name.starts_with("patch_") {
            // Folded in f32: w * s, (b - 1) * s with s = 2 / sqrt(1 + 1e-5).
            let sc = 2.0 / (1.0f32 + 1e-5).sqrt();
            let want: Vec<f32> = if name.ends_with("weight") {
                t.data.iter().map(|v| v * sc).collect()
            } else {
                t.data.iter().map(|v| (v - 1.0) * sc).collect()
            };
            let worst = got
                .data
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst < 1e-6, "{name}: {worst}");
        } else if name.ends_with("pos_embed") {
            let d = t.shape[1];
            let src = HostTensor::new(&[1, 26, d], t.data[..26 * d].to_vec());
            let want = pos_embed::resize_pos_embed(&src, 8, name).unwrap();
            assert_eq!(got.data, want.data, "{name}");
        } else {
            assert_eq!(got.data, t.data, "{name}");
        }
    }
    assert!(out
        .ignored
        .contains(&"text_encoder.token_embedding.weight".to_string()));
    assert!(out.ignored.contains(&"backbone.rope.freqs_cos".to_string()));
    assert_eq!(out.rows.len(), w.len());
}

#[test]
fn a_rope_table_for_another_grid_or_scale_is_an_error() {
    let (_, mut sd) = tqt_state_dict();
    let c = Config::tiny();
    // Positions scaled by another pt_seq_len than EVA02's 16.
    let (cos, _) = eva02_tables(c.grid(), c.head_dim(), 14.0, 10000.0).unwrap();
    sd.insert("sne_backbone.blocks.1.attn.rope.freqs_cos".into(), cos);
    let e = convert(&source(&sd), None).unwrap_err().to_string();
    assert!(
        e.contains("sne_backbone.blocks.1.attn.rope.freqs_cos: differs from EVA02's table"),
        "{e}"
    );
    sd.insert(
        "backbone.rope.freqs_sin".into(),
        HostTensor::new(&[2, 2], vec![0.0; 4]),
    );
    let e = convert(&source(&sd), None).unwrap_err().to_string();
    assert!(
        e.contains("backbone.rope.freqs_sin [2, 2]: the engine's RoPE table is [64, 16]"),
        "{e}"
    );
}

#[test]
fn missing_unknown_and_misshaped_keys_are_listed_together() {
    let (_, mut sd) = tqt_state_dict();
    sd.remove("backbone.norm.weight");
    sd.insert("backbone.mystery".into(), HostTensor::new(&[1], vec![0.0]));
    sd.insert(
        "decode_head.cls_embed.bias".into(),
        HostTensor::new(&[4], vec![0.0; 4]),
    );
    let e = convert(&source(&sd), None).unwrap_err().to_string();
    for needle in [
        "missing (1)",
        "backbone.norm.weight",
        "unknown (1)",
        "backbone.mystery",
        "wrong shape (1)",
        "decode_head.cls_embed.bias",
    ] {
        assert!(e.contains(needle), "`{needle}` not in: {e}");
    }
}

#[test]
fn a_checkpoint_saved_before_deploy_says_how_to_export() {
    let (_, mut sd) = tqt_state_dict();
    sd.remove("cached_prototypes");
    let e = convert(&source(&sd), None).unwrap_err().to_string();
    assert!(
        e.contains("switch_to_deploy()") && e.contains("cached_prototypes"),
        "{e}"
    );
}

fn write_safetensors(path: &std::path::Path, sd: &BTreeMap<String, HostTensor>, dtype: Dtype) {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = sd
        .iter()
        .map(|(k, t)| {
            let b = match dtype {
                Dtype::F32 => t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                Dtype::F16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::f16::from_f32(*v).to_le_bytes())
                    .collect(),
                Dtype::BF16 => t
                    .data
                    .iter()
                    .flat_map(|v| half::bf16::from_f32(*v).to_le_bytes())
                    .collect(),
                _ => unreachable!(),
            };
            (format!("state_dict.module.{k}"), b, t.shape.clone())
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(k, b, s)| (k.clone(), TensorView::new(dtype, s.clone(), b).unwrap()))
        .collect();
    safetensors::serialize_to_file(views, None, path).unwrap();
}

#[test]
fn safetensors_in_f32_f16_and_bf16_with_prefixes_convert_alike() {
    let (_, sd) = tqt_state_dict();
    let dir = crate::testing::scratch_dir("convert");
    let mut outs = Vec::new();
    for dtype in [Dtype::F32, Dtype::F16] {
        let p = dir.join(format!("{dtype:?}.safetensors"));
        write_safetensors(&p, &sd, dtype);
        let src = Source::read(&p).unwrap();
        assert!(
            src.tensors.contains_key("backbone.norm.weight"),
            "prefixes stripped"
        );
        outs.push(convert(&src, None).unwrap());
    }
    // The synthetic values are f16 already: f32 and f16 files give the same weights.
    assert_eq!(outs[0].weights.tensors(), outs[1].weights.tensors());
    let p = dir.join("bf16.safetensors");
    write_safetensors(&p, &sd, Dtype::BF16);
    convert(&Source::read(&p).unwrap(), None).unwrap();
    // Truncated and corrupted files, and integer weights, are errors naming the file.
    let bytes = std::fs::read(dir.join("F32.safetensors")).unwrap();
    let cut = dir.join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert!(Source::read(&cut)
        .err()
        .unwrap()
        .to_string()
        .contains("cut.safetensors"));
    let bad = dir.join("bad.safetensors");
    std::fs::write(&bad, b"\xff\xff\xff\xff\xff\xff\xff\x7fnot json").unwrap();
    assert!(Source::read(&bad)
        .err()
        .unwrap()
        .to_string()
        .contains("bad.safetensors"));
    let ints = dir.join("ints.safetensors");
    let data = vec![0u8; 16];
    let view = TensorView::new(Dtype::I64, vec![2], &data).unwrap();
    safetensors::serialize_to_file(
        vec![("backbone.norm.weight".to_string(), view)],
        None,
        &ints,
    )
    .unwrap();
    let e = Source::read(&ints).err().unwrap().to_string();
    assert!(
        e.contains("I64") && e.contains("backbone.norm.weight"),
        "{e}"
    );
    assert!(Source::read(&dir.join("x.pth"))
        .err()
        .unwrap()
        .to_string()
        .contains("x.pth"));
    std::fs::remove_dir_all(&dir).unwrap();
}
