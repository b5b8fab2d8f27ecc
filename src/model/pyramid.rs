//! The patch pyramid (`patch_fpn`), shared by both branches: from the feature block's
//! tokens as a [W, G, G] map (p3), `patch_expand1` (ConvTranspose 2x2 s2 + BN + GELU)
//! gives p2 at 2G, `patch_expand2` on p2 gives p1 at 4G (RGB only: the normal branch's p1
//! is unused), and `patch_merge1` (Conv 3x3 s2 p1 + BN + GELU) gives p4 at G/2. BN is
//! folded into the convolutions' weights and biases by the converter.

use super::backend::{Backend, ConvSpec};
use super::weights::{Init, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;

/// Pyramid levels, finest first; p1 only for the RGB branch. Maps are [W, H, W].
pub struct Pyramid<T> {
    pub p1: Option<T>,
    pub p2: T,
    pub p3: T,
    pub p4: T,
}

/// The pyramid's weights (BN already folded in).
pub fn specs(c: &Config) -> Vec<Spec> {
    let w = c.backbone.width;
    let std_t = Init::Normal(1.0 / (w as f32).sqrt());
    let std_3 = Init::Normal(1.0 / ((9 * w) as f32).sqrt());
    let mut s = Vec::new();
    for name in ["patch_expand1", "patch_expand2"] {
        s.push(Spec::new(format!("{name}.0.weight"), &[w, w, 2, 2], std_t));
        s.push(Spec::new(
            format!("{name}.0.bias"),
            &[w],
            Init::Normal(0.02),
        ));
    }
    s.push(Spec::new("patch_merge1.0.weight", &[w, w, 3, 3], std_3));
    s.push(Spec::new("patch_merge1.0.bias", &[w], Init::Normal(0.02)));
    s
}

/// Builds the levels from `feature` [G*G, W] tokens and dumps `{branch}.p1..p4`.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    branch: &str,
    feature: &B::T,
    with_p1: bool,
) -> Result<Pyramid<B::T>> {
    let (w, g) = (c.backbone.width, c.grid());
    let p3 = be.transpose(feature, &[w, g, g])?;
    let expand = |be: &mut B, x: &B::T, name: &str| -> Result<B::T> {
        let (wt, b) = (
            be.weight(&format!("{name}.0.weight"))?,
            be.weight(&format!("{name}.0.bias"))?,
        );
        be.conv_transpose(x, &wt, Some(&b), Activation::Gelu)
    };
    let p2 = expand(be, &p3, "patch_expand1")?;
    let p1 = if with_p1 {
        Some(expand(be, &p2, "patch_expand2")?)
    } else {
        None
    };
    let (wt, b) = (
        be.weight("patch_merge1.0.weight")?,
        be.weight("patch_merge1.0.bias")?,
    );
    let spec = ConvSpec {
        stride: 2,
        pad: 1,
        act: Activation::Gelu,
        out_tokens: false,
        out: None,
    };
    let p4 = be.conv2d(&p3, &wt, Some(&b), spec)?;
    if let Some(p1) = &p1 {
        be.dump(&format!("{branch}.p1"), p1)?;
    }
    be.dump(&format!("{branch}.p2"), &p2)?;
    if with_p1 {
        // rgb.p3 is listed among the dumps; sne.p3 is the same as sne.block{k}.
        be.dump(&format!("{branch}.p3"), &p3)?;
    }
    be.dump(&format!("{branch}.p4"), &p4)?;
    Ok(Pyramid { p1, p2, p3, p4 })
}
