//! The whole OT-Drive network on preprocessed inputs: the encoder half, the pixel decoder,
//! the transformer decoder, and the map resized to the frame (DESIGN §1 steps 2-8).

use super::backend::Backend;
use super::weights::Spec;
use super::{encoder, mask_decoder, pixel_decoder};
use crate::config::Config;
use crate::error::Result;
use crate::ops::resize::Mode;

/// Every weight the network reads.
pub fn specs(c: &Config) -> Vec<Spec> {
    let mut s = encoder::specs(c);
    s.extend(pixel_decoder::specs(c));
    s.extend(mask_decoder::specs(c));
    s
}

/// Runs the network on the normalised inputs `rgb` and `normal` ([3, S, S] f16) and
/// returns the per-class probabilities `seg.prob` [C, frame.0, frame.1] (f32, bilinear
/// from the 4G x 4G map); every DESIGN §2 tensor is dumped on the way.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    rgb: &B::T,
    normal: &B::T,
    frame: (usize, usize),
) -> Result<B::T> {
    be.dump("input.rgb", rgb)?;
    be.dump("input.normal", normal)?;
    let enc = encoder::forward(be, c, rgb, normal)?;
    be.stage("pixel_decoder");
    let px = pixel_decoder::forward(be, c, &enc.levels, &enc.text)?;
    be.stage("mask_decoder");
    let seg = mask_decoder::forward(be, c, &px, &enc.text)?;
    be.stage("output");
    let prob = be.resize(&seg, frame, Mode::Bilinear)?;
    be.dump("seg.prob", &prob)?;
    Ok(prob)
}

#[cfg(test)]
#[path = "network_tests.rs"]
pub(crate) mod tests;
