//! OT fusion at the levels the config names (p2, p3, p4): for each level, both branches'
//! features are transported onto the projected text, and the mean of the two barycentric
//! projections replaces the RGB level (`_ot_fusion`, mode 'mean', in the reference).
//!
//! ```text
//! s_b  = resize(score_b, level)                   bilinear, align_corners=False
//! nu   = soft_union(s_rgb, s_sne, T_ot)            shared by both branches
//! t    = text_proj(T)                              [anchors, C]
//! C_b  = 1 - cos(f_b, t)                           [pixels, anchors]
//! P_b  = row_normalise(sinkhorn(C_b, nu))
//! F    = 0.5 (P_rgb @ t + P_sne @ t)               [C, H, W]
//! ```

use super::backend::Backend;
use super::layers::{linear, Bias};
use super::weights::{linear_specs, Init, Spec};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::cosine::CosineOpt;
use crate::ops::elementwise::Unary;
use crate::ops::resize::Mode;
use crate::ops::sinkhorn::{Init as SinkInit, Sinkhorn};
use crate::tensor::DType;

/// `text_proj` and the learnable OT temperature.
pub fn specs(c: &Config) -> Vec<Spec> {
    let mut s = Vec::new();
    linear_specs(
        &mut s,
        "text_proj",
        c.backbone.embed_dim,
        c.backbone.width,
        true,
    );
    s.push(Spec::new(
        "ot_score_prior_temperature",
        &[1],
        Init::Const(0.1),
    ));
    s
}

/// The reference's Sinkhorn settings from the config.
pub fn sinkhorn_options(c: &Config) -> Sinkhorn {
    Sinkhorn {
        eps: c.ot.eps,
        max_iter: c.ot.max_iter,
        thresh: c.ot.thresh,
        delta: 1e-8,
        plan_delta: 1e-8,
        init: SinkInit::Zero,
    }
}

/// Fuses one level: `rgb`, `sne` are [C, H, W] maps, `scores` both branches' score maps
/// [2 anchors, G, G]; returns the fused [C, H, W] map.
#[allow(clippy::too_many_arguments)]
pub fn fuse_level<B: Backend>(
    be: &mut B,
    c: &Config,
    level: usize,
    rgb: &B::T,
    sne: &B::T,
    scores: &B::T,
    t: &B::T,
    temperature: f32,
) -> Result<B::T> {
    if c.ot.lambda != 0.5 {
        return Err(Error::Config(format!(
            "OT lambda {} is not implemented: the reference fuses with the mean (0.5)",
            c.ot.lambda
        )));
    }
    let shape = be.shape(rgb);
    let (ch, h, w) = (shape[0], shape[1], shape[2]);
    // Both branches' score maps at this level's size, one resize.
    let maps = be.resize(scores, (h, w), Mode::Bilinear)?;
    let maps = be.reshape(&maps, &[be.shape(scores)[0], h * w])?;
    let nu = be.soft_union(&maps, temperature)?;
    be.dump(&format!("ot.l{level}.nu"), &nu)?;
    let opt = sinkhorn_options(c);
    // The costs 1 - cos of every pixel with each anchor, read from the maps in place:
    // [2 pixels, anchors], RGB's then the normals'.
    let pixels = [
        be.reshape(rgb, &[ch, h * w])?,
        be.reshape(sne, &[ch, h * w])?,
    ];
    let cost_of = CosineOpt {
        channels_first: true,
        then: Some(Unary::OneMinus),
        ..Default::default()
    };
    let costs = be.cosine_pair([&pixels[0], &pixels[1]], t, cost_of)?;
    let anchors = be.shape(t)[0];
    // Both branches' plans as one batch of two problems sharing nu.
    let costs = be.reshape(&costs, &[2, h * w, anchors])?;
    let both = be.sinkhorn(&costs, &nu, &opt)?;
    let both = be.reshape(&both, &[2 * h * w, anchors])?;
    let mut plans = Vec::new();
    for (i, name) in ["rgb", "sne"].into_iter().enumerate() {
        let plan = be.slice_rows(&both, i * h * w, h * w)?;
        be.dump(&format!("ot.l{level}.plan_{name}"), &plan)?;
        plans.push(plan);
    }
    // f16: what the pixel decoder's input convolutions read.
    let fused = be.barycentric(&[&plans[0], &plans[1]], t, true, DType::F16)?;
    let fused = be.reshape(&fused, &[ch, h, w])?;
    be.dump(&format!("ot.l{level}.fused"), &fused)?;
    Ok(fused)
}

/// `text_proj(T)`: the text in the visual width, [anchors, C].
pub fn project_text<B: Backend>(be: &mut B, text: &B::T) -> Result<B::T> {
    linear(be, text, "text_proj", Bias::Own, Activation::None, None)
}
