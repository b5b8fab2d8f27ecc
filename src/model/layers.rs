//! Named layers on top of [`Backend`]: a LayerNorm or Linear found by its weights' names.

use super::backend::Backend;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::tensor::DType;

/// LayerNorm with the weights `{name}.weight` and `{name}.bias`.
pub fn norm<B: Backend>(be: &mut B, x: &B::T, name: &str, eps: f32) -> Result<B::T> {
    norm_to(be, x, name, eps, None)
}

/// [`norm`] writing `out` (on the GPU): an f32 stream normalised into f16 GEMM input.
pub fn norm_to<B: Backend>(
    be: &mut B,
    x: &B::T,
    name: &str,
    eps: f32,
    out: Option<DType>,
) -> Result<B::T> {
    let g = be.weight(&format!("{name}.weight"))?;
    let b = be.weight(&format!("{name}.bias"))?;
    be.layer_norm(x, &g, &b, eps, out)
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
    linear_to(be, x, name, bias, act, residual, None)
}

/// [`linear`] writing `out` (on the GPU): f32 output of f16 operands.
pub fn linear_to<B: Backend>(
    be: &mut B,
    x: &B::T,
    name: &str,
    bias: Bias,
    act: Activation,
    residual: Option<&B::T>,
    out: Option<DType>,
) -> Result<B::T> {
    let w = be.weight(&format!("{name}.weight"))?;
    let b = match bias {
        Bias::None => None,
        Bias::Own => Some(be.weight(&format!("{name}.bias"))?),
        Bias::Named(n) => Some(be.weight(n)?),
    };
    be.linear(x, &w, b.as_ref(), act, residual, out)
}

/// `residual + out_proj(attention(q_proj(q), k_proj(k), v_proj(v)))`, PyTorch's
/// `nn.MultiheadAttention` (its packed `in_proj` stored as `{name}.{q,k,v}_proj`, all
/// with biases), scale head_dim^-0.5. `mask`: see [`Backend::attention`].
#[allow(clippy::too_many_arguments)]
pub fn mha<B: Backend>(
    be: &mut B,
    name: &str,
    q: &B::T,
    k: &B::T,
    v: &B::T,
    heads: usize,
    mask: Option<&B::T>,
    residual: &B::T,
) -> Result<B::T> {
    let proj = |be: &mut B, x: &B::T, p: &str| {
        linear(
            be,
            x,
            &format!("{name}.{p}"),
            Bias::Own,
            Activation::None,
            None,
        )
    };
    let (qp, kp, vp) = (
        proj(be, q, "q_proj")?,
        proj(be, k, "k_proj")?,
        proj(be, v, "v_proj")?,
    );
    let width = be.shape(&qp)[1];
    let scale = ((width / heads) as f32).powf(-0.5);
    let a = be.attention(&qp, &kp, &vp, heads, scale, mask)?;
    linear(
        be,
        &a,
        &format!("{name}.out_proj"),
        Bias::Own,
        Activation::None,
        Some(residual),
    )
}

/// mmcv's FFN with identity: `x + fc2(relu(fc1(x)))`, `{name}.layers.0.0` and
/// `{name}.layers.1`.
pub fn ffn<B: Backend>(be: &mut B, name: &str, x: &B::T) -> Result<B::T> {
    let h = linear(
        be,
        x,
        &format!("{name}.layers.0.0"),
        Bias::Own,
        Activation::Relu,
        None,
    )?;
    linear(
        be,
        &h,
        &format!("{name}.layers.1"),
        Bias::Own,
        Activation::None,
        Some(x),
    )
}
