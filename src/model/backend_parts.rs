//! The compositions [`super::Backend`]'s default methods run, and the GPU plan falls back
//! to where a fused kernel does not fit: each fused step as the ops it stands for.

use super::{After, Backend, MlpLayer, NormIn, QueryIn, Roped, SelfAttn};
use crate::error::Result;
use crate::model::precision::dtype;
use crate::ops::activation::Activation;
use crate::ops::deform_attn::DeformAttn;
use crate::ops::elementwise::Unary;
use crate::ops::resize::{Mode, ResizeOpt};
use crate::tensor::DType;

/// `outs` with its first `rope.planes` tensors rotated by [`Backend::ropes`]: what
/// [`Backend::linears_roped`] does after the linears where the rotation is not fused.
pub(crate) fn rope_first<B: Backend + ?Sized>(
    be: &mut B,
    mut outs: Vec<B::T>,
    rope: Roped<'_, B::T>,
) -> Result<Vec<B::T>> {
    let xs: Vec<&B::T> = outs[..rope.planes].iter().collect();
    let rotated = be.ropes(&xs, rope.cos, rope.sin, rope.heads, rope.start)?;
    outs.splice(..rope.planes, rotated);
    Ok(outs)
}

/// The queries' Linear layer, then the attention: what [`Backend::projected_attention`]
/// does where the plan does not compute the queries in the attention's dispatch.
pub(crate) fn projected_apart<B: Backend + ?Sized>(
    be: &mut B,
    (x, input): (&B::T, QueryIn<'_, B::T>),
    q_layer: &(String, Option<String>),
    (k, v): (&B::T, &B::T),
    heads: usize,
    mask: Option<&B::T>,
) -> Result<B::T> {
    let layers = std::slice::from_ref(q_layer);
    let mut q = match input {
        QueryIn::AsIs => be.linears(x, None, layers, None)?,
        QueryIn::Add(a) => be.linears(x, Some((a, 1)), layers, None)?,
        QueryIn::Norm(n) => be.normed_linears(x, n, layers, After::Linears, None)?,
    };
    let q = q.remove(0);
    let scale = head_scale(be.shape(&q)[1], heads);
    be.attention(&q, k, v, heads, scale, mask)
}

/// head_dim^-0.5 for queries `width` wide in `heads` heads: the attention scale of
/// [`Backend::projected_attention`].
pub(crate) fn head_scale(width: usize, heads: usize) -> f32 {
    ((width / heads.max(1)) as f32).powf(-0.5)
}

/// The cast, then the layers: what [`Backend::linears_as`] does where the plan cannot
/// read `x` as it is.
pub(crate) fn cast_then_linears<B: Backend + ?Sized>(
    be: &mut B,
    x: &B::T,
    dtype: DType,
    add: Option<(&B::T, usize)>,
    layers: &[(String, Option<String>)],
    out: Option<DType>,
) -> Result<Vec<B::T>> {
    let x = be.cast(x, dtype)?;
    be.linears(&x, add, layers, out)
}

/// The norm, then the layers: what [`Backend::normed_linears`] does where the norm is not
/// fused into the GEMM.
pub(crate) fn norm_first<B: Backend + ?Sized>(
    be: &mut B,
    x: &B::T,
    n: NormIn<'_, B::T>,
    layers: &[(String, Option<String>)],
    after: After<'_, B::T>,
    out: Option<DType>,
) -> Result<Vec<B::T>> {
    let h = match n.gate {
        Some(g) => be.swiglu_layer_norm(x, g, n.gamma, n.beta, n.eps, n.out)?,
        None => be.layer_norm(x, n.gamma, n.beta, n.eps, n.out)?,
    };
    match after {
        After::Linears => be.linears(&h, None, layers, out),
        After::Roped(rope) => be.linears_roped(&h, layers, out, rope),
        After::Linear { act, residual } => {
            let (w, b) = one_layer(layers)?;
            let (w, b) = layer_weights(be, w, b)?;
            Ok(vec![be.linear(&h, &w, b.as_ref(), act, residual, out)?])
        }
    }
}

/// A Linear layer's weight and optional bias, by names ([`Backend::weight`]).
pub(crate) fn layer_weights<B: Backend + ?Sized>(
    be: &mut B,
    w: &str,
    b: Option<&str>,
) -> Result<(B::T, Option<B::T>)> {
    let w = be.weight(w)?;
    Ok((w, b.map(|b| be.weight(b)).transpose()?))
}

/// The residual Linear, then the MLP with its output as the residual: what
/// [`Backend::linear_mlp`] does where the plan does not run them as one dispatch.
pub(crate) fn linear_then_mlp<B: Backend + ?Sized>(
    be: &mut B,
    (a, (w, b)): (&B::T, &(String, Option<String>)),
    x: &B::T,
    norm_in: Option<NormIn<'_, B::T>>,
    layers: &[MlpLayer],
) -> Result<B::T> {
    let (w, b) = layer_weights(be, w, b.as_deref())?;
    let h = be.linear(a, &w, b.as_ref(), Activation::None, Some(x), None)?;
    be.mlp(&h, norm_in, layers, Some(&h), None)
}

/// The weight and bias names of [`After::Linear`]'s one layer, an error for any other
/// count.
pub(crate) fn one_layer(layers: &[(String, Option<String>)]) -> Result<(&str, Option<&str>)> {
    match layers {
        [(w, b)] => Ok((w, b.as_deref())),
        _ => Err(crate::error::Error::Plan(format!(
            "a Linear layer with an activation or residual after a norm takes one layer, got {}",
            layers.len()
        ))),
    }
}

/// [`Backend::linear`] (`(bias, act, residual)`), then a LayerNorm of its output: what
/// [`Backend::linear_normed`] does where the norm is not in the GEMM's epilogue.
pub(crate) fn linear_then_norm<B: Backend + ?Sized>(
    be: &mut B,
    x: &B::T,
    w: &B::T,
    (bias, act, residual): (Option<&B::T>, Activation, Option<&B::T>),
    (gamma, beta, eps): (&B::T, &B::T, f32),
) -> Result<B::T> {
    let y = be.linear(x, w, bias, act, residual, None)?;
    be.layer_norm(&y, gamma, beta, eps, None)
}

/// [`Backend::mlp`]'s chain one layer at a time: the first through
/// [`Backend::normed_linears`] where there is `norm_in`, the last through
/// [`Backend::linear_normed`] where there is `norm_out`, the others [`Backend::linear`].
pub(crate) fn layer_by_layer<B: Backend + ?Sized>(
    be: &mut B,
    x: &B::T,
    norm_in: Option<NormIn<'_, B::T>>,
    layers: &[MlpLayer],
    residual: Option<&B::T>,
    norm_out: Option<(&B::T, &B::T, f32)>,
) -> Result<B::T> {
    let (mut h, mut norm_in): (Option<B::T>, _) = (None, norm_in);
    for (i, (w, b, act)) in layers.iter().enumerate() {
        let last = i + 1 == layers.len();
        let residual = residual.filter(|_| last);
        let input = h.as_ref().unwrap_or(x);
        // The first layer takes the norm.
        let y = match norm_in.take() {
            Some(n) => {
                let after = After::Linear {
                    act: *act,
                    residual,
                };
                let one = [(w.clone(), b.clone())];
                let y = be.normed_linears(x, n, &one, after, None)?.remove(0);
                match norm_out.filter(|_| last) {
                    Some((g, beta, eps)) => be.layer_norm(&y, g, beta, eps, None)?,
                    None => y,
                }
            }
            None => {
                let (w, b) = layer_weights(be, w, b.as_deref())?;
                match norm_out.filter(|_| last) {
                    Some(n) => be.linear_normed(input, &w, b.as_ref(), *act, residual, n)?,
                    None => be.linear(input, &w, b.as_ref(), *act, residual, None)?,
                }
            }
        };
        h = Some(y);
    }
    h.ok_or_else(|| crate::error::Error::Plan("an MLP of no layers".into()))
}

/// [`Backend::deform_sample`] as its parts: the value by [`Backend::linear`], the
/// offsets and logits by [`Backend::linears`] (one GEMM where their shapes match), then
/// [`Backend::deform_attn`].
pub(crate) fn deform_apart<B: Backend + ?Sized>(
    be: &mut B,
    (query, pos): (&B::T, &B::T),
    [value, sampling @ ..]: &[(String, Option<String>); 3],
    refs: &B::T,
    opt: &DeformAttn,
) -> Result<B::T> {
    let (w, b) = layer_weights(be, &value.0, value.1.as_deref())?;
    let value = be.linear(query, &w, b.as_ref(), Activation::None, None, None)?;
    let mut ow = be.linears(query, Some((pos, 2)), sampling, None)?;
    let logits = ow.pop().expect("two layers");
    let offsets = ow.pop().expect("two layers");
    be.deform_attn(&value, &offsets, &logits, refs, opt)
}

/// [`Backend::self_attention`] as its parts: the pre layer by [`Backend::linear_normed`];
/// q, k, v by [`Backend::normed_linears`] or [`Backend::linears`];
/// [`Backend::attention`]; the output by [`Backend::linear_normed`] or
/// [`Backend::linear`]; the FFN by [`Backend::mlp`].
pub(crate) fn attention_apart<B: Backend + ?Sized>(
    be: &mut B,
    x: &B::T,
    a: &SelfAttn<'_, B::T>,
) -> Result<B::T> {
    let none = Activation::None;
    let u = match &a.pre {
        Some(pre) => {
            let (w, b) = layer_weights(be, &pre.layer.0, pre.layer.1.as_deref())?;
            be.linear_normed(x, &w, b.as_ref(), none, Some(pre.residual), pre.norm)?
        }
        None => x.clone(),
    };
    let p = match (a.norm_in, a.pos) {
        (Some(n), None) => be.normed_linears(&u, n, &a.qkv, After::Linears, None)?,
        (None, pos) => be.linears(&u, pos.map(|p| (p, 2)), &a.qkv, None)?,
        (Some(_), Some(_)) => {
            return Err(crate::error::Error::Plan(
                "a self-attention block with both a norm of its input and a position \
                 embedding"
                    .into(),
            ))
        }
    };
    let [q, k, v]: [B::T; 3] = p
        .try_into()
        .map_err(|_| crate::error::Error::Plan("three projections expected".into()))?;
    let o = be.attention(&q, &k, &v, a.heads, a.scale, None)?;
    let (w, b) = layer_weights(be, &a.out.0, a.out.1.as_deref())?;
    let z = match a.norm_out {
        Some(n) => be.linear_normed(&o, &w, b.as_ref(), none, Some(&u), n)?,
        None => be.linear(&o, &w, b.as_ref(), none, Some(&u), None)?,
    };
    match &a.ffn {
        Some(f) => be.mlp(&z, None, &f.layers, Some(&z), Some(f.norm)),
        None => Ok(z),
    }
}

/// [`Backend::hidden_keys`] from the full-size logits [Q, H, W]: their decision values
/// (the other run's, where the CPU reference follows one) in the precision's dtype for
/// the resize, resized bilinear to `size` and thresholded at sigmoid 0.5, as [Q, Ho Wo].
pub(crate) fn hidden_apart<B: Backend + ?Sized>(
    be: &mut B,
    name: &str,
    logits: &B::T,
    size: (usize, usize),
) -> Result<B::T> {
    let mask = be.decision_logits(name, logits)?;
    let mask = be.cast(&mask, dtype(be.precision().mask_resize))?;
    let hide = ResizeOpt {
        then: Some(Unary::SigmoidBelowHalf),
        ..Default::default()
    };
    let small = be.resize_to(&mask, size, Mode::Bilinear, hide)?;
    let q = be.shape(&small)[0];
    be.reshape(&small, &[q, size.0 * size.1])
}
