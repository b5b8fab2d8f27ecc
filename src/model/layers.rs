//! Named layers on top of [`Backend`]: a LayerNorm or Linear found by its weights' names.

use super::backend::Backend;
use crate::error::Result;
use crate::ops::activation::Activation;

/// LayerNorm with the weights `{name}.weight` and `{name}.bias`.
pub fn norm<B: Backend>(be: &mut B, x: &B::T, name: &str, eps: f32) -> Result<B::T> {
    let g = be.weight(&format!("{name}.weight"))?;
    let b = be.weight(&format!("{name}.bias"))?;
    be.layer_norm(x, &g, &b, eps)
}

/// Where a Linear layer's bias is.
#[derive(Clone, Copy, Debug)]
pub enum Bias<'a> {
    None,
    /// `{name}.bias`
    Own,
    /// A weight of another name (EVA02's `attn.q_bias`).
    Named(&'a str),
}

/// `act(x @ {name}.weight^T + bias) + residual`.
pub fn linear<B: Backend>(
    be: &mut B,
    x: &B::T,
    name: &str,
    bias: Bias,
    act: Activation,
    residual: Option<&B::T>,
) -> Result<B::T> {
    let w = be.weight(&format!("{name}.weight"))?;
    let b = match bias {
        Bias::None => None,
        Bias::Own => Some(be.weight(&format!("{name}.bias"))?),
        Bias::Named(n) => Some(be.weight(n)?),
    };
    be.linear(x, &w, b.as_ref(), act, residual)
}
