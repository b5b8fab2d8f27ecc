//! The transformer decoder and prediction heads (`decode_head`, tqt's `tqtHead` on
//! Mask2Former): one query per text anchor, masked cross-attention to the pixel
//! decoder's memory levels in turn, and the semantic map.
//!
//! ```text
//! query = text_proj(T)   (Linear, ReLU, Linear);  qpos = query_embed
//! level l: src_l = memory_l + level_embed[l], key_l = src_l + sine(H_l, W_l)
//! head(query) -> class = cls_embed(post_norm(query)),
//!                mask  = mask_embed(post_norm(query)) . mask_features,
//!                hide  = sigmoid(bilinear(mask -> next level's size)) < 0.5
//! layer i (level i % 3):
//!   query = LN0(MHA(q = query + qpos, k = key_l, v = src_l, hide))
//!   query = LN1(MHA(q = k = query + qpos, v = query))
//!   query = LN2(FFN(query))
//! seg = softmax(class)[:, :C] . sigmoid(mask)     after the last layer
//! ```
//! Prediction i (`dec.{i}.class` [Q, C + 1], `dec.{i}.mask` [Q, H1, W1]) is made after
//! i layers. A query whose mask hides every key attends to all of them.

use super::backend::Backend;
use super::layers::{
    cross_attention, kv_projections, linear, mlp, normed_linear, self_attention, Around, Bias, Norm,
};
use super::pixel_decoder::{embedding_row, ffn_specs, mha_specs, position, PixelOut};
use super::precision;
use super::weights::{linear_specs, norm_specs, Init, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::elementwise::Binary;
use crate::tensor::DType;

const PREFIX: &str = "decode_head";

/// Every weight of the transformer decoder and the heads.
pub fn specs(c: &Config) -> Vec<Spec> {
    let (d, e, q) = (&c.decode, c.backbone.embed_dim, c.scene.anchors);
    let w = d.width;
    let mut s = Vec::new();
    linear_specs(&mut s, &format!("{PREFIX}.text_proj.0"), e, w, true);
    linear_specs(&mut s, &format!("{PREFIX}.text_proj.2"), w, w, true);
    s.push(Spec::new(
        format!("{PREFIX}.query_embed.weight"),
        &[q, w],
        Init::Normal(1.0),
    ));
    s.push(Spec::new(
        format!("{PREFIX}.level_embed.weight"),
        &[3, w],
        Init::Normal(1.0),
    ));
    for i in 0..d.decoder_layers {
        let ln = format!("{PREFIX}.transformer_decoder.layers.{i}");
        mha_specs(&mut s, &format!("{ln}.attentions.0"), w);
        mha_specs(&mut s, &format!("{ln}.attentions.1"), w);
        ffn_specs(&mut s, &format!("{ln}.ffns.0"), w, d.ffn_hidden);
        for n in 0..3 {
            norm_specs(&mut s, &format!("{ln}.norms.{n}"), w);
        }
    }
    norm_specs(
        &mut s,
        &format!("{PREFIX}.transformer_decoder.post_norm"),
        w,
    );
    linear_specs(
        &mut s,
        &format!("{PREFIX}.cls_embed"),
        w,
        c.class_names.len() + 1,
        true,
    );
    for m in [0, 2, 4] {
        linear_specs(&mut s, &format!("{PREFIX}.mask_embed.{m}"), w, w, true);
    }
    s
}

/// One prediction: class logits [Q, C + 1], mask logits [Q, H1, W1], and, when `hide_at`
/// names a level size, the keys the next layer hides there [Q, H_l * W_l].
struct Prediction<T> {
    class: T,
    mask: T,
    hide: Option<T>,
}

/// Prediction `i` (dumped as `dec.{i}.*`).
fn predict<B: Backend>(
    be: &mut B,
    c: &Config,
    i: usize,
    query: &B::T,
    mask_features: &B::T,
    hide_at: Option<(usize, usize)>,
) -> Result<Prediction<B::T>> {
    // post_norm feeds the class head and the mask embedding's first layer; each GEMM
    // normalises as it reads the query (the class head is dead work but at the last
    // prediction, and is left out of the plan there).
    let post_norm = format!("{PREFIX}.transformer_decoder.post_norm");
    let n = Norm::named(&post_norm, c.decode.ln_eps);
    let none = Activation::None;
    let cls = format!("{PREFIX}.cls_embed");
    let class = normed_linear(be, query, n, (&cls, Bias::Own), none, None)?;
    let p = be.precision();
    let out = Some(precision::dtype(p.mask_embed));
    let embed = |i| format!("{PREFIX}.mask_embed.{i}");
    let relu = Activation::Relu;
    let (e0, e2, e4) = (embed(0), embed(2), embed(4));
    let layers = [
        (&e0[..], Bias::Own, relu),
        (&e2[..], Bias::Own, relu),
        (&e4[..], Bias::Own, none),
    ];
    let m = mlp(be, query, Some(Norm { out, ..n }), &layers, None, None)?;
    let fs = be.shape(mask_features);
    let flat = be.reshape(mask_features, &[fs[0], fs[1] * fs[2]])?;
    let q = be.shape(query)[0];
    // The product is computed in f32 and written as the logits' dtype.
    let m = precision::at(be, &m, p.mask_embed || p.mask_logits)?;
    let mask = be.matmul(&m, &flat)?;
    let mask = precision::at(be, &mask, p.mask_logits)?;
    let mask = be.reshape(&mask, &[q, fs[1], fs[2]])?;
    let hide = match hide_at {
        Some(size) => {
            let name = format!("dec.{i}.mask");
            Some(be.hidden_keys(&name, &mask, (&m, mask_features), size)?)
        }
        None => None,
    };
    Ok(Prediction { class, mask, hide })
}

/// Runs the decoder on the pixel decoder's output and the refined text T [anchors, E];
/// dumps `dec.{i}.class`, `dec.{i}.mask` and `seg.logits128`. Returns the semantic map
/// [C, H1, W1] f32.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    px: &PixelOut<B::T>,
    text: &B::T,
) -> Result<B::T> {
    let d = &c.decode;
    // Per level: the values, and the keys' position embedding (keys = values + it).
    let mut src = Vec::new();
    let mut pos = Vec::new();
    for (l, &(h, w)) in px.sizes.iter().enumerate() {
        let lvl = embedding_row(be, &format!("{PREFIX}.level_embed.weight"), l)?;
        src.push(be.binary(&px.memory[l], &lvl, Binary::Add)?);
        pos.push(position(be, c, &format!("{PREFIX}.position.{l}"), h, w)?);
    }
    let q = linear(
        be,
        text,
        &format!("{PREFIX}.text_proj.0"),
        Bias::Own,
        Activation::Relu,
        None,
    )?;
    let q = linear(
        be,
        &q,
        &format!("{PREFIX}.text_proj.2"),
        Bias::Own,
        Activation::None,
        None,
    )?;
    let mut query = precision::at(be, &q, be.precision().query)?;
    let qpos = be.weight(&format!("{PREFIX}.query_embed.weight"))?;
    let levels = px.sizes.len();
    let dump = |be: &mut B, i: usize, p: &Prediction<B::T>| -> Result<()> {
        be.dump(&format!("dec.{i}.class"), &p.class)?;
        be.dump(&format!("dec.{i}.mask"), &p.mask)
    };
    let hide_at = |i: usize| (i < d.decoder_layers).then(|| px.sizes[i % levels]);
    let layer = |i: usize| format!("{PREFIX}.transformer_decoder.layers.{i}");
    let mut pred = predict(be, c, 0, &query, &px.mask_features, hide_at(0))?;
    dump(be, 0, &pred)?;
    // Per level, the keys and values of every layer that attends to it (layers l,
    // l + levels, ...), projected together where the level is first read.
    let mut kv = Vec::with_capacity(levels);
    for i in 0..d.decoder_layers {
        let l = i % levels;
        let ln = layer(i);
        if i < levels {
            let names: Vec<String> = (l..d.decoder_layers)
                .step_by(levels)
                .map(|j| format!("{}.attentions.0", layer(j)))
                .collect();
            kv.push(kv_projections(
                be,
                &names,
                Bias::Own,
                (&src[l], None),
                Some(&pos[l]),
            )?);
        }
        let (k, v) = &kv[l][i / levels];
        let hide = pred.hide.as_ref();
        let cross = format!("{ln}.attentions.0");
        let a = cross_attention(be, &cross, (&query, Some(&qpos)), (k, v), d.heads, hide)?;
        let (out0, norm) = (format!("{cross}.out_proj"), |n| format!("{ln}.norms.{n}"));
        let (n0, n1, n2) = (norm(0), norm(1), norm(2));
        let ffn0 = format!("{ln}.ffns.0");
        // The cross-attention's output projection and norm, the self-attention and the
        // FFN: one block ([`Backend::self_attention`]).
        let around = Around {
            pre: Some((&out0, &query, (&n0, d.ln_eps))),
            norm_in: None,
            pos: Some(&qpos),
            norm_out: Some((&n1, d.ln_eps)),
            ffn: Some((&ffn0, (&n2, d.ln_eps))),
        };
        let sa = (&format!("{ln}.attentions.1")[..], Bias::Own, "out_proj");
        query = self_attention(be, &a, sa, d.heads, around)?;
        pred = predict(be, c, i + 1, &query, &px.mask_features, hide_at(i + 1))?;
        dump(be, i + 1, &pred)?;
    }
    // The semantic map reads both in f32 (exact casts where they are f16).
    let class = be.cast(&pred.class, DType::F32)?;
    let mask = be.cast(&pred.mask, DType::F32)?;
    let seg = be.seg_map(&class, &mask)?;
    be.dump("seg.logits128", &seg)?;
    Ok(seg)
}
