//! The encoder half of OT-Drive (DESIGN §1 steps 1-7): both backbones, the pyramid, the
//! Scene Anchor Generator, the context decoders, the score maps and OT fusion, up to the
//! fused multi-scale features the decode head reads.

use super::backend::Backend;
use super::weights::{Init, Spec};
use super::{backbone, context_decoder, ot_fusion, pyramid, scene_anchor};
use crate::config::Config;
use crate::error::Result;
use crate::ops::cosine::CosineOpt;
use crate::ops::elementwise::Binary;

/// Levels p1..p4 after fusion ([C, H, W]); the refined text T [anchors, E].
pub struct Encoded<T> {
    pub levels: [T; 4],
    pub text: T,
}

/// Every weight the encoder reads.
pub fn specs(c: &Config) -> Vec<Spec> {
    let e = c.backbone.embed_dim;
    let mut s = backbone::specs(c, "backbone");
    s.extend(backbone::specs(c, "sne_backbone"));
    s.extend(pyramid::specs(c));
    s.extend(scene_anchor::specs(c));
    s.extend(context_decoder::specs(c, "context_decoder"));
    s.extend(context_decoder::specs(c, "context_decoder_sne"));
    s.extend(ot_fusion::specs(c));
    // gamma and gamma_sne are trunc-normal(std 1) in the reference's init; never zero here.
    s.push(Spec::new("gamma", &[e], Init::Normal(1.0)));
    s.push(Spec::new("gamma_sne", &[e], Init::Normal(1.0)));
    s
}

/// Both branches' score maps, [2 anchors, G, G] (RGB's, then the normals'): the cosine
/// of each visual embedding of `tokens` with each text row, the two computed together;
/// dumps `score.rgb` and `score.sne`.
fn score_maps<B: Backend>(be: &mut B, c: &Config, tokens: [&B::T; 2], text: &B::T) -> Result<B::T> {
    let (g, a) = (c.grid(), c.scene.anchors);
    let maps = CosineOpt {
        out_maps: true,
        ..Default::default()
    };
    let s = be.cosine_pair(tokens, text, maps)?; // [2 anchors, G*G]
    for (i, name) in ["rgb", "sne"].into_iter().enumerate() {
        let m = be.slice_rows(&s, i * a, a)?;
        be.dump_as(&format!("score.{name}"), &m, &[a, g, g])?;
    }
    be.reshape(&s, &[2 * a, g, g])
}

/// Runs the encoder on the normalised inputs `x` (RGB) and `n` (normals), [3, S, S] f16
/// each, and dumps every DESIGN §2 tensor of these stages after `input.*`.
pub fn forward<B: Backend>(be: &mut B, c: &Config, x: &B::T, n: &B::T) -> Result<Encoded<B::T>> {
    c.validate()?;
    be.stage("backbone.rgb");
    let r = backbone::forward(be, c, "backbone", "rgb", x)?;
    be.stage("backbone.sne");
    let s = backbone::forward(be, c, "sne_backbone", "sne", n)?;
    be.stage("pyramid");
    let pr = pyramid::forward(be, c, "rgb", &r.feature, true)?;
    let ps = pyramid::forward(be, c, "sne", &s.feature, false)?;

    be.stage("scene+context");
    let anchor = scene_anchor::forward(be, c, &r.cls)?;
    let d = context_decoder::forward(be, c, "context_decoder", &anchor, &r.all)?;
    let d_sne = context_decoder::forward(be, c, "context_decoder_sne", &anchor, &s.all)?;
    let (gamma, gamma_sne) = (be.weight("gamma")?, be.weight("gamma_sne")?);
    let d = be.binary(&d, &gamma, Binary::Mul)?;
    let d_sne = be.binary(&d_sne, &gamma_sne, Binary::Mul)?;
    let text = be.binary(&anchor, &d, Binary::Add)?;
    let text = be.binary(&text, &d_sne, Binary::Add)?;
    be.dump("text.refined", &text)?;

    be.stage("ot_fusion");
    let scores = score_maps(be, c, [&r.tokens, &s.tokens], &text)?;
    let t = ot_fusion::project_text(be, &text)?;
    let temperature = be.scalar("ot_score_prior_temperature")?;
    // Config::validate keeps OT levels within 1..=4; p1 has no normal counterpart.
    let p1 = pr.p1.expect("the RGB pyramid has p1");
    let mut levels = [p1, pr.p2, pr.p3, pr.p4];
    let sne_levels = [None, Some(ps.p2), Some(ps.p3), Some(ps.p4)];
    for &l in &c.ot.levels {
        let Some(sne) = &sne_levels[l - 1] else {
            return Err(crate::error::Error::Config(format!(
                "OT level {l} has no normal-branch feature"
            )));
        };
        levels[l - 1] =
            ot_fusion::fuse_level(be, c, l, &levels[l - 1], sne, &scores, &t, temperature)?;
    }
    Ok(Encoded { levels, text })
}
