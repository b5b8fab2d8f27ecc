//! The Scene Anchor Generator: the RGB CLS embedding's cosine with the cached attribute
//! text embeddings, a softmax with temperature `tau` per attribute, the joint scene
//! distribution as their outer product (index w * |L| * |R| + l * |R| + r), and the anchor
//! text as the probability-weighted sum of the cached scene prototypes.
//!
//! - `cls`: [1, E]. Weights: `cached_{weather,light,road}_embs` [n, E], `tau` (scalar),
//!   `cached_prototypes` [scenes, anchors * E] (the [24, 2, 512] buffer, flattened).
//! - Output: the anchor text T [anchors, E], f32.

use super::backend::Backend;
use super::weights::{Init, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::cosine::CosineOpt;

/// The generator's weights: the deploy-time buffers of `switch_to_deploy()`.
pub fn specs(c: &Config) -> Vec<Spec> {
    let (e, sc) = (c.backbone.embed_dim, &c.scene);
    vec![
        Spec::new(
            "cached_weather_embs",
            &[sc.weather.len(), e],
            Init::Normal(1.0),
        ),
        Spec::new("cached_light_embs", &[sc.light.len(), e], Init::Normal(1.0)),
        Spec::new("cached_road_embs", &[sc.road.len(), e], Init::Normal(1.0)),
        Spec::new(
            "cached_prototypes",
            &[sc.scenes(), sc.anchors * e],
            Init::Normal(1.0),
        ),
        // tau is learnable; CLIP's 0.07 is its initial value. Synthetic weights use 0.5 so
        // that the attribute distributions stay soft for cosines of random vectors.
        Spec::new("tau", &[1], Init::Const(0.5)),
    ]
}

/// Outer product of two distributions given as rows [1, a] and [1, b]: [1, a * b].
fn outer<B: Backend>(be: &mut B, a: &B::T, b: &B::T, na: usize, nb: usize) -> Result<B::T> {
    let col = be.transpose(a, &[na, 1])?;
    let bcol = be.transpose(b, &[nb, 1])?;
    let m = be.linear(&col, &bcol, None, Activation::None, None, None)?; // [na, nb]
    be.reshape(&m, &[1, na * nb])
}

/// Runs the generator; dumps `sag.weather`, `sag.light`, `sag.road`, `sag.joint`,
/// `sag.anchor`.
pub fn forward<B: Backend>(be: &mut B, c: &Config, cls: &B::T) -> Result<B::T> {
    let sc = &c.scene;
    let inv_tau = 1.0 / be.scalar("tau")?;
    let mut probs = Vec::new();
    for (name, n) in [
        ("weather", sc.weather.len()),
        ("light", sc.light.len()),
        ("road", sc.road.len()),
    ] {
        let embs = be.weight(&format!("cached_{name}_embs"))?;
        // [1, n]: the cosines (F.normalize on both sides), softmax(cos / tau).
        let attr = CosineOpt {
            softmax: Some(inv_tau),
            ..Default::default()
        };
        let p = be.cosine_to(cls, &embs, attr)?;
        be.dump_as(&format!("sag.{name}"), &p, &[n])?;
        probs.push((p, n));
    }
    let (w, l, r) = (&probs[0], &probs[1], &probs[2]);
    let wl = outer(be, &w.0, &l.0, w.1, l.1)?;
    let joint = outer(be, &wl, &r.0, w.1 * l.1, r.1)?;
    be.dump_as("sag.joint", &joint, &[sc.scenes()])?;
    let protos = be.weight("cached_prototypes")?;
    let anchor = be.matmul(&joint, &protos)?; // [1, anchors * E]
    let anchor = be.reshape(&anchor, &[sc.anchors, c.backbone.embed_dim])?;
    be.dump("sag.anchor", &anchor)?;
    Ok(anchor)
}
