//! The pixel decoder (`decode_head.pixel_decoder`, tqt's
//! `AttntqdmMSDeformAttnPixelDecoder`): deformable self-attention over p4, p3, p2, with
//! cross-attention to the text, then one FPN step onto p1 and `mask_feature`.
//!
//! ```text
//! level i (p4, p3, p2):  x_i = GN(conv1x1(p))         input_convs.i
//!                        pos_i = sine(H_i, W_i) + level_encoding[i]
//! query = [x_0; x_1; x_2]  (tokens, coarse first), text_k = text_proj(T)
//! per layer:  query = LN0(query + output_proj(MSDeformAttn(query + pos, value_proj(query))))
//!             query = LN1(MHA(q = query + pos, k = text_k + text_pos_embed, v = text_k))
//!             query = LN2(FFN(query))                      (ReLU, identity added)
//! memory = post_norm(query), split back into the three levels
//! y = GN+ReLU(conv3x3(GN(conv1x1(p1)) + bilinear(memory_2 -> p1 size)))
//! mask_features = conv1x1(y)
//! ```
//! Maps are [C, H, W]; reference points are the tokens' own pixel centres on every level.

use super::backend::{Backend, ConvSpec};
use super::layers::{ffn, kv_projections, linear_normed, linear_to, mha, norm_to, Bias};
use super::position::sine_position;
use super::weights::{linear_specs, norm_specs, Init, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::deform_attn::{reference_points, DeformAttn};
use crate::ops::elementwise::Binary;
use crate::ops::resize::Mode;
use crate::tensor::{DType, HostTensor};

const PREFIX: &str = "decode_head.pixel_decoder";

/// What the transformer decoder reads.
pub struct PixelOut<T> {
    /// [width, H1, W1] at p1's size.
    pub mask_features: T,
    /// The three memory levels as tokens [H_l * W_l, width], coarse first.
    pub memory: [T; 3],
    /// (H_l, W_l) of the memory levels.
    pub sizes: [(usize, usize); 3],
}

/// Map sizes of the deformable levels (p4, p3, p2) for `c`.
pub fn level_sizes(c: &Config) -> [(usize, usize); 3] {
    let g = c.grid();
    [(g / 2, g / 2), (g, g), (2 * g, 2 * g)]
}

/// A conv's weight [out, inp, k, k] (std 1/sqrt(fan-in)) and, when `bias`, its bias.
pub(crate) fn conv_specs(
    s: &mut Vec<Spec>,
    name: &str,
    inp: usize,
    out: usize,
    k: usize,
    bias: bool,
) {
    let std = 1.0 / ((inp * k * k) as f32).sqrt();
    s.push(Spec::new(
        format!("{name}.weight"),
        &[out, inp, k, k],
        Init::Normal(std),
    ));
    if bias {
        s.push(Spec::new(
            format!("{name}.bias"),
            &[out],
            Init::Normal(0.02),
        ));
    }
}

/// `nn.MultiheadAttention` under `name` as [`mha`] reads it.
pub(crate) fn mha_specs(s: &mut Vec<Spec>, name: &str, width: usize) {
    for p in ["q_proj", "k_proj", "v_proj", "out_proj"] {
        linear_specs(s, &format!("{name}.{p}"), width, width, true);
    }
}

/// mmcv's FFN under `name` as [`ffn`] reads it.
pub(crate) fn ffn_specs(s: &mut Vec<Spec>, name: &str, width: usize, hidden: usize) {
    linear_specs(s, &format!("{name}.layers.0.0"), width, hidden, true);
    linear_specs(s, &format!("{name}.layers.1"), hidden, width, true);
}

/// Every weight of the pixel decoder.
pub fn specs(c: &Config) -> Vec<Spec> {
    let (d, cin, e) = (&c.decode, c.backbone.width, c.backbone.embed_dim);
    let w = d.width;
    let samples = 3 * d.points * d.heads;
    let mut s = Vec::new();
    for i in 0..3 {
        conv_specs(
            &mut s,
            &format!("{PREFIX}.input_convs.{i}.conv"),
            cin,
            w,
            1,
            true,
        );
        norm_specs(&mut s, &format!("{PREFIX}.input_convs.{i}.gn"), w);
    }
    s.push(Spec::new(
        format!("{PREFIX}.level_encoding.weight"),
        &[3, w],
        Init::Normal(1.0),
    ));
    linear_specs(&mut s, &format!("{PREFIX}.text_proj"), e, w, true);
    s.push(Spec::new(
        format!("{PREFIX}.text_pos_embed.weight"),
        &[c.scene.anchors, w],
        Init::Normal(1.0),
    ));
    for l in 0..d.pixel_layers {
        let ln = format!("{PREFIX}.encoder.layers.{l}");
        let a0 = format!("{ln}.attentions.0");
        linear_specs(&mut s, &format!("{a0}.value_proj"), w, w, true);
        linear_specs(&mut s, &format!("{a0}.output_proj"), w, w, true);
        linear_specs(&mut s, &format!("{a0}.attention_weights"), w, samples, true);
        // Offsets of a few pixels, as mmcv's initial grid pattern gives, so that points
        // spread over neighbours and some leave the map.
        s.push(Spec::new(
            format!("{a0}.sampling_offsets.weight"),
            &[2 * samples, w],
            Init::Normal(0.5 / (w as f32).sqrt()),
        ));
        s.push(Spec::new(
            format!("{a0}.sampling_offsets.bias"),
            &[2 * samples],
            Init::Normal(2.0),
        ));
        mha_specs(&mut s, &format!("{ln}.attentions.1"), w);
        ffn_specs(&mut s, &format!("{ln}.ffns.0"), w, d.ffn_hidden);
        for n in 0..3 {
            norm_specs(&mut s, &format!("{ln}.norms.{n}"), w);
        }
    }
    norm_specs(&mut s, &format!("{PREFIX}.encoder.post_norm"), w);
    conv_specs(
        &mut s,
        &format!("{PREFIX}.lateral_convs.0.conv"),
        cin,
        w,
        1,
        false,
    );
    norm_specs(&mut s, &format!("{PREFIX}.lateral_convs.0.gn"), w);
    conv_specs(
        &mut s,
        &format!("{PREFIX}.output_convs.0.conv"),
        w,
        w,
        3,
        false,
    );
    norm_specs(&mut s, &format!("{PREFIX}.output_convs.0.gn"), w);
    conv_specs(&mut s, &format!("{PREFIX}.mask_feature"), w, w, 1, true);
    s
}

/// `act(GN(conv(x)))`, the conv under `{name}.conv` (stride 1, `pad`), the GN `{name}.gn`.
fn conv_gn<B: Backend>(
    be: &mut B,
    c: &Config,
    x: &B::T,
    name: &str,
    bias: bool,
    pad: usize,
    act: Activation,
) -> Result<B::T> {
    let w = be.weight(&format!("{name}.conv.weight"))?;
    let b = if bias {
        Some(be.weight(&format!("{name}.conv.bias"))?)
    } else {
        None
    };
    let spec = ConvSpec {
        stride: 1,
        pad,
        act: Activation::None,
        out_tokens: false,
        out: None,
    };
    let y = be.conv2d(x, &w, b.as_ref(), spec)?;
    let (g, bt) = (
        be.weight(&format!("{name}.gn.weight"))?,
        be.weight(&format!("{name}.gn.bias"))?,
    );
    be.group_norm(&y, &g, &bt, c.decode.gn_groups, c.decode.gn_eps, act)
}

/// Row `i` of the embedding table `name` [n, width], as a [width] vector.
pub(crate) fn embedding_row<B: Backend>(be: &mut B, name: &str, i: usize) -> Result<B::T> {
    let table = be.weight(name)?;
    let width = be.shape(&table)[1];
    let row = be.slice_rows(&table, i, 1)?;
    be.reshape(&row, &[width])
}

/// The sine encoding of an h x w map as f16 tokens, a plan constant.
pub(crate) fn position<B: Backend>(
    be: &mut B,
    c: &Config,
    name: &str,
    h: usize,
    w: usize,
) -> Result<B::T> {
    let table = sine_position(h, w, c.decode.width, c.decode.pos_temperature);
    be.constant(name, &table, DType::F16)
}

/// Every level's sine position plus its row of `level_encoding`, the levels' tokens
/// concatenated [sum h w, width]: one f16 plan constant, summed in f32 on the host.
fn level_positions<B: Backend>(be: &mut B, c: &Config, sizes: &[(usize, usize)]) -> Result<B::T> {
    let d = &c.decode;
    let levels = be.host_weight(&format!("{PREFIX}.level_encoding.weight"))?;
    let mut data = Vec::new();
    for (i, &(h, w)) in sizes.iter().enumerate() {
        let table = sine_position(h, w, d.width, d.pos_temperature);
        let level = &levels.data[i * d.width..][..d.width];
        for token in table.data.chunks(d.width) {
            data.extend(token.iter().zip(level).map(|(p, l)| p + l));
        }
    }
    let rows = data.len() / d.width;
    let table = HostTensor::new(&[rows, d.width], data);
    be.constant(&format!("{PREFIX}.position"), &table, DType::F16)
}

/// Runs the pixel decoder on the fused levels p1..p4 and the refined text T [anchors, E];
/// dumps `pixel.memory.{0,1,2}` and `pixel.mask_features`.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    levels: &[B::T; 4],
    text: &B::T,
) -> Result<PixelOut<B::T>> {
    let d = &c.decode;
    let (w, eps) = (d.width, d.ln_eps);
    let sizes = level_sizes(c);
    let mut maps = Vec::new();
    for i in 0..sizes.len() {
        let level = be.cast(&levels[3 - i], DType::F16)?; // a no-op where fusion wrote f16
        let x = conv_gn(
            be,
            c,
            &level,
            &format!("{PREFIX}.input_convs.{i}"),
            true,
            0,
            Activation::None,
        )?;
        maps.push(x);
    }
    let mut query = be.concat_tokens(&maps.iter().collect::<Vec<_>>())?;
    let pos = level_positions(be, c, &sizes)?;
    let refs = be.constant(
        &format!("{PREFIX}.reference_points"),
        &reference_points(&sizes),
        DType::F32,
    )?;
    let geometry = DeformAttn {
        heads: d.heads,
        points: d.points,
        levels: sizes.to_vec(),
    };
    let text_k = linear_to(
        be,
        text,
        (&format!("{PREFIX}.text_proj"), Bias::Own),
        Activation::None,
        None,
        Some(DType::F16),
    )?;
    let text_pos = be.weight(&format!("{PREFIX}.text_pos_embed.weight"))?;
    let layer = |l: usize| format!("{PREFIX}.encoder.layers.{l}");
    // Every layer's text keys and values at once: they all read the same text.
    let names: Vec<String> = (0..d.pixel_layers)
        .map(|l| format!("{}.attentions.1", layer(l)))
        .collect();
    let text_kv = kv_projections(be, &names, Bias::Own, (&text_k, None), Some(&text_pos))?;
    for (l, (tk, tv)) in text_kv.iter().enumerate() {
        let ln = layer(l);
        let a0 = format!("{ln}.attentions.0");
        // The value from the query; offsets and weights from query + pos, the sum taken
        // as their GEMMs read it.
        let named = |n: &str| {
            let name = format!("{a0}.{n}");
            (format!("{name}.weight"), Some(format!("{name}.bias")))
        };
        let layers = [
            named("value_proj"),
            named("sampling_offsets"),
            named("attention_weights"),
        ];
        let sampled = be.deform_sample((&query, &pos), &layers, &refs, &geometry)?;
        let (out, norm0) = (format!("{a0}.output_proj"), format!("{ln}.norms.0"));
        let none = Activation::None;
        query = linear_normed(
            be,
            &sampled,
            (&out, Bias::Own),
            none,
            Some(&query),
            (&norm0, eps),
        )?;
        query = mha(
            be,
            &format!("{ln}.attentions.1"),
            (&query, Some(&pos)),
            (tk, tv),
            d.heads,
            None,
            &query,
            (&format!("{ln}.norms.1"), eps),
        )?;
        let norm2 = format!("{ln}.norms.2");
        query = ffn(be, &format!("{ln}.ffns.0"), &query, (&norm2, eps))?;
    }
    let f32_out = be.precision().pixel_out;
    let query = norm_to(
        be,
        &query,
        &format!("{PREFIX}.encoder.post_norm"),
        eps,
        f32_out.then_some(DType::F32),
    )?;
    let mut memory = Vec::new();
    let mut start = 0;
    let mut finest = None;
    for (i, &(h, ww)) in sizes.iter().enumerate() {
        let m = be.slice_rows(&query, start, h * ww)?;
        start += h * ww;
        let map = be.transpose(&m, &[w, h, ww])?;
        be.dump(&format!("pixel.memory.{i}"), &map)?;
        memory.push(m);
        finest = Some(map);
    }
    let finest = finest.expect("three levels");
    let s1 = 4 * c.grid();
    let lateral = conv_gn(
        be,
        c,
        &levels[0],
        &format!("{PREFIX}.lateral_convs.0"),
        false,
        0,
        Activation::None,
    )?;
    let up = be.resize(&finest, (s1, s1), Mode::Bilinear)?;
    let y = be.binary(&lateral, &up, Binary::Add)?;
    let y = conv_gn(
        be,
        c,
        &y,
        &format!("{PREFIX}.output_convs.0"),
        false,
        1,
        Activation::Relu,
    )?;
    let (mw, mb) = (
        be.weight(&format!("{PREFIX}.mask_feature.weight"))?,
        be.weight(&format!("{PREFIX}.mask_feature.bias"))?,
    );
    let spec = ConvSpec {
        stride: 1,
        pad: 0,
        act: Activation::None,
        out_tokens: false,
        out: f32_out.then_some(DType::F32),
    };
    let mask_features = be.conv2d(&y, &mw, Some(&mb), spec)?;
    be.dump("pixel.mask_features", &mask_features)?;
    let memory: [B::T; 3] = memory
        .try_into()
        .unwrap_or_else(|_| unreachable!("three levels"));
    Ok(PixelOut {
        mask_features,
        memory,
        sizes,
    })
}
