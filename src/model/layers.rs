//! Named layers on top of [`Backend`]: a LayerNorm or Linear found by its weights' names.

use super::backend::{After, Backend, FfnAfter, MlpLayer, NormIn, PreLinear, QueryIn, SelfAttn};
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
    let (g, b) = norm_weights(be, name)?;
    be.layer_norm(x, &g, &b, eps, out)
}

/// A LayerNorm by its weights' names, in front of [`normed_linears_to`]'s layers:
/// `{name}.weight` and `{name}.bias`, over `silu(x) * gate` where `gate` is given, written
/// `out` on the GPU where it is not fused ([`NormIn`]). Copy whatever `T` is: it only
/// borrows the gate.
#[derive(Debug)]
pub struct Norm<'a, T> {
    pub name: &'a str,
    pub eps: f32,
    pub gate: Option<&'a T>,
    pub out: Option<DType>,
}

impl<T> Clone for Norm<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for Norm<'_, T> {}

impl<'a, T> Norm<'a, T> {
    /// The norm `name` of the input itself, written in the input's dtype.
    pub fn named(name: &'a str, eps: f32) -> Self {
        Norm {
            name,
            eps,
            gate: None,
            out: None,
        }
    }

    /// The [`NormIn`] of this norm with its weights `(gamma, beta)`.
    fn with<'b>(self, (gamma, beta): &'b (T, T)) -> NormIn<'b, T>
    where
        'a: 'b,
    {
        NormIn {
            gamma,
            beta,
            eps: self.eps,
            gate: self.gate,
            out: self.out,
        }
    }
}

/// `after`'s layers `{name}` of the norm `n` of `x` ([`Backend::normed_linears`]).
pub fn normed_linears_to<B: Backend>(
    be: &mut B,
    x: &B::T,
    n: Norm<'_, B::T>,
    layers: &[(&str, Bias)],
    after: After<'_, B::T>,
    out: Option<DType>,
) -> Result<Vec<B::T>> {
    let weights = norm_weights(be, n.name)?;
    be.normed_linears(x, n.with(&weights), &weight_names(layers), after, out)
}

/// [`linear`] of the norm `n` of `x`: `act(norm(x) @ {name}.weight^T + bias) + residual`.
pub fn normed_linear<B: Backend>(
    be: &mut B,
    x: &B::T,
    n: Norm<'_, B::T>,
    (name, bias): (&str, Bias),
    act: Activation,
    residual: Option<&B::T>,
) -> Result<B::T> {
    let after = After::Linear { act, residual };
    let mut outs = normed_linears_to(be, x, n, &[(name, bias)], after, None)?;
    Ok(outs.pop().expect("one layer"))
}

/// A LayerNorm's `{name}.weight` and `{name}.bias`.
fn norm_weights<B: Backend>(be: &mut B, name: &str) -> Result<(B::T, B::T)> {
    Ok((
        be.weight(&format!("{name}.weight"))?,
        be.weight(&format!("{name}.bias"))?,
    ))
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

impl Bias<'_> {
    /// The bias weight's name for the layer `name`, if it has one.
    fn of(self, name: &str) -> Option<String> {
        match self {
            Bias::None => None,
            Bias::Own => Some(format!("{name}.bias")),
            Bias::Named(n) => Some(n.to_string()),
        }
    }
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
    linear_to(be, x, (name, bias), act, residual, None)
}

/// [`linear`] written as `out` on the GPU ([`Backend::linear`]'s `out`).
pub fn linear_to<B: Backend>(
    be: &mut B,
    x: &B::T,
    (name, bias): (&str, Bias),
    act: Activation,
    residual: Option<&B::T>,
    out: Option<DType>,
) -> Result<B::T> {
    let w = be.weight(&format!("{name}.weight"))?;
    let b = bias.of(name).map(|b| be.weight(&b)).transpose()?;
    be.linear(x, &w, b.as_ref(), act, residual, out)
}

/// [`linear`], then the LayerNorm `norm` (its weights' name and eps) of its output: a
/// post-norm block's residual branch and its norm ([`Backend::linear_normed`]).
pub fn linear_normed<B: Backend>(
    be: &mut B,
    x: &B::T,
    (name, bias): (&str, Bias),
    act: Activation,
    residual: Option<&B::T>,
    (norm, eps): (&str, f32),
) -> Result<B::T> {
    let w = be.weight(&format!("{name}.weight"))?;
    let b = bias.of(name).map(|b| be.weight(&b)).transpose()?;
    let (gamma, beta) = norm_weights(be, norm)?;
    be.linear_normed(x, &w, b.as_ref(), act, residual, (&gamma, &beta, eps))
}

/// Linear layers `{name}` of one input, each with its bias, no activation or residual:
/// [`Backend::linears`], which the GPU plan runs as one GEMM. `add`: `(a, n)`, added to
/// `x` for the first `n` layers.
pub fn linears_to<B: Backend>(
    be: &mut B,
    x: &B::T,
    add: Option<(&B::T, usize)>,
    layers: &[(&str, Bias)],
    out: Option<DType>,
) -> Result<Vec<B::T>> {
    be.linears(x, add, &weight_names(layers), out)
}

/// The weight and bias names of layers `{name}`.
fn weight_names(layers: &[(&str, Bias)]) -> Vec<(String, Option<String>)> {
    layers
        .iter()
        .map(|&(name, bias)| (format!("{name}.weight"), bias.of(name)))
        .collect()
}

/// The keys and values of the attentions `names` (`{name}.k_proj`, `{name}.v_proj`, with
/// biases `bias`) over one input, for all of them at once: k_proj of `v + k_add` (added as
/// the GEMM reads `v`) and v_proj of `v`, as one [`Backend::linears`], which the GPU plan
/// runs as one GEMM (layers of one input and shape). `cast`: `v` cast to this dtype first
/// ([`Backend::linears_as`]). Returns `(k, v)` per name, in order: the cross-attentions
/// of a decoder's layers that read the same memory.
pub fn kv_projections<B: Backend>(
    be: &mut B,
    names: &[String],
    bias: Bias,
    (v, cast): (&B::T, Option<DType>),
    k_add: Option<&B::T>,
) -> Result<Vec<(B::T, B::T)>> {
    let ks: Vec<String> = names.iter().map(|n| format!("{n}.k_proj")).collect();
    let vs: Vec<String> = names.iter().map(|n| format!("{n}.v_proj")).collect();
    let layers: Vec<(&str, Bias)> = ks.iter().chain(&vs).map(|n| (&n[..], bias)).collect();
    let add = k_add.map(|a| (a, names.len()));
    let mut keys = match cast {
        Some(t) => be.linears_as(v, t, add, &weight_names(&layers), None)?,
        None => linears_to(be, v, add, &layers, None)?,
    };
    let values = keys.split_off(names.len());
    Ok(keys.into_iter().zip(values).collect())
}

/// `attention(q_proj(q + q_add), k, v)`: the cross-attention of PyTorch's
/// `nn.MultiheadAttention` (its packed `in_proj` stored as `{name}.{q,k,v}_proj`, all with
/// biases) up to its output projection, scale head_dim^-0.5. `q_add`: the queries'
/// position embedding, added as q_proj reads them; k and v already projected
/// ([`kv_projections`]). `mask`: see [`Backend::attention`].
pub fn cross_attention<B: Backend>(
    be: &mut B,
    name: &str,
    (q, q_add): (&B::T, Option<&B::T>),
    (k, v): (&B::T, &B::T),
    heads: usize,
    mask: Option<&B::T>,
) -> Result<B::T> {
    let qn = format!("{name}.q_proj");
    let layer = &weight_names(&[(&qn[..], Bias::Own)])[0];
    let input = q_add.map_or(QueryIn::AsIs, QueryIn::Add);
    be.projected_attention(q, input, layer, (k, v), heads, mask)
}

/// `attention(q_proj(norm(x)), k, v)`, the queries' Linear layer `name` (with `bias`) of
/// the norm `n` of `x`, k and v already projected, scale head_dim^-0.5, no mask: a
/// pre-norm decoder's cross-attention up to its output projection.
pub fn normed_cross_attention<B: Backend>(
    be: &mut B,
    (name, bias): (&str, Bias),
    x: &B::T,
    n: Norm<'_, B::T>,
    kv: (&B::T, &B::T),
    heads: usize,
) -> Result<B::T> {
    let weights = norm_weights(be, n.name)?;
    let layer = &weight_names(&[(name, bias)])[0];
    be.projected_attention(x, QueryIn::Norm(n.with(&weights)), layer, kv, heads, None)
}

/// [`cross_attention`], then `{name}.out_proj` plus `residual`, then the LayerNorm `norm`
/// (name, eps) of the sum, as the post-norm decoders have it.
#[allow(clippy::too_many_arguments)]
pub fn mha<B: Backend>(
    be: &mut B,
    name: &str,
    q: (&B::T, Option<&B::T>),
    kv: (&B::T, &B::T),
    heads: usize,
    mask: Option<&B::T>,
    residual: &B::T,
    norm: (&str, f32),
) -> Result<B::T> {
    let a = cross_attention(be, name, q, kv, heads, mask)?;
    let out = format!("{name}.out_proj");
    let none = Activation::None;
    linear_normed(be, &a, (&out, Bias::Own), none, Some(residual), norm)
}

/// What [`self_attention`] puts around the attention, by names: a Linear layer before
/// (with its residual and post-norm), a norm of the block's input (pre-norm blocks) or
/// the queries' position embedding added to q's and k's input, a norm (name, eps) of
/// the block's sum (post-norm blocks), and an FFN after ([`ffn`], with its norm).
#[derive(Clone, Copy, Debug)]
pub struct Around<'a, T> {
    pub pre: Option<(&'a str, &'a T, (&'a str, f32))>,
    pub norm_in: Option<Norm<'a, T>>,
    pub pos: Option<&'a T>,
    pub norm_out: Option<(&'a str, f32)>,
    pub ffn: Option<(&'a str, (&'a str, f32))>,
}

/// [`Backend::self_attention`] by names: `{name}.{q,k,v}_proj` with biases `qkv_bias`,
/// then `{name}.{out}` with its own bias, `heads` of scale (W / heads)^-0.5 for x [M, W],
/// `around` as given; the block's input is its residual.
pub fn self_attention<B: Backend>(
    be: &mut B,
    x: &B::T,
    (name, qkv_bias, out): (&str, Bias, &str),
    heads: usize,
    around: Around<'_, B::T>,
) -> Result<B::T> {
    let (qn, kn, vn) = (
        format!("{name}.q_proj"),
        format!("{name}.k_proj"),
        format!("{name}.v_proj"),
    );
    let names = weight_names(&[(&qn, qkv_bias), (&kn, qkv_bias), (&vn, qkv_bias)]);
    let qkv: [(String, Option<String>); 3] = names.try_into().expect("three layers");
    let own = |layer: &str| weight_names(&[(layer, Bias::Own)]).remove(0);
    let weights = |be: &mut B, n: Option<&str>| n.map(|n| norm_weights(be, n)).transpose();
    let w_pre = weights(be, around.pre.map(|(_, _, (n, _))| n))?;
    let w_in = weights(be, around.norm_in.map(|n| n.name))?;
    let w_out = weights(be, around.norm_out.map(|(n, _)| n))?;
    let w_ffn = weights(be, around.ffn.map(|(_, (n, _))| n))?;
    fn with_eps<T>(w: &Option<(T, T)>, eps: f32) -> Option<(&T, &T, f32)> {
        w.as_ref().map(|(g, b)| (g, b, eps))
    }
    let width = *be.shape(x).last().unwrap_or(&0);
    let a = SelfAttn {
        pre: around.pre.map(|(layer, residual, (_, eps))| PreLinear {
            layer: own(layer),
            residual,
            norm: with_eps(&w_pre, eps).expect("fetched with the layer"),
        }),
        norm_in: around.norm_in.zip(w_in.as_ref()).map(|(n, w)| n.with(w)),
        pos: around.pos,
        qkv,
        heads,
        scale: ((width / heads.max(1)) as f32).powf(-0.5),
        out: own(&format!("{name}.{out}")),
        norm_out: around.norm_out.and_then(|(_, eps)| with_eps(&w_out, eps)),
        ffn: around.ffn.map(|(f, (_, eps))| FfnAfter {
            layers: ffn_layers(f),
            norm: with_eps(&w_ffn, eps).expect("fetched with the layers"),
        }),
    };
    be.self_attention(x, &a)
}

/// mmcv's FFN with identity, `x + fc2(relu(fc1(x)))` (`{name}.layers.0.0` and
/// `{name}.layers.1`), then the LayerNorm `norm` (name, eps) of it.
pub fn ffn<B: Backend>(be: &mut B, name: &str, x: &B::T, norm: (&str, f32)) -> Result<B::T> {
    let (weights_out, eps) = (norm_weights(be, norm.0)?, norm.1);
    let (g, b) = &weights_out;
    be.mlp(x, None, &ffn_layers(name), Some(x), Some((g, b, eps)))
}

/// The layers of mmcv's FFN `{name}`: `{name}.layers.0.0` (ReLU) and `{name}.layers.1`.
fn ffn_layers(name: &str) -> [MlpLayer; 2] {
    let (fc1, fc2) = (format!("{name}.layers.0.0"), format!("{name}.layers.1"));
    [
        mlp_layer(&fc1, Bias::Own, Activation::Relu),
        mlp_layer(&fc2, Bias::Own, Activation::None),
    ]
}

/// The [`MlpLayer`] of the Linear layer `{name}`.
fn mlp_layer(name: &str, bias: Bias, act: Activation) -> MlpLayer {
    (format!("{name}.weight"), bias.of(name), act)
}

/// [`Backend::mlp`] by names: layers `{name}` with their biases and activations, the
/// norm `norm_in` of `x` first (its `gate` must be none), the last layer plus `residual`,
/// then the LayerNorm `norm_out` (name, eps).
pub fn mlp<B: Backend>(
    be: &mut B,
    x: &B::T,
    norm_in: Option<Norm<'_, B::T>>,
    layers: &[(&str, Bias, Activation)],
    residual: Option<&B::T>,
    norm_out: Option<(&str, f32)>,
) -> Result<B::T> {
    let named = mlp_layers(layers);
    let weights_in = norm_in.map(|n| norm_weights(be, n.name)).transpose()?;
    let weights_out = norm_out.map(|(n, _)| norm_weights(be, n)).transpose()?;
    let norm_in = norm_in.zip(weights_in.as_ref()).map(|(n, w)| n.with(w));
    let norm_out = norm_out
        .zip(weights_out.as_ref())
        .map(|((_, eps), (g, b))| (g, b, eps));
    be.mlp(x, norm_in, &named, residual, norm_out)
}

/// The [`MlpLayer`]s of the Linear layers `{name}`.
fn mlp_layers(layers: &[(&str, Bias, Activation)]) -> Vec<MlpLayer> {
    layers
        .iter()
        .map(|&(name, bias, act)| mlp_layer(name, bias, act))
        .collect()
}

/// [`Backend::linear_mlp`] by names: `h + mlp(norm_in(h))`, `h = x + pre(a)` with `pre`
/// the Linear layer `{name}` (with its bias), the MLP's layers and norm as [`mlp`]'s.
pub fn linear_mlp<B: Backend>(
    be: &mut B,
    (a, pre): (&B::T, (&str, Bias)),
    x: &B::T,
    norm_in: Option<Norm<'_, B::T>>,
    layers: &[(&str, Bias, Activation)],
) -> Result<B::T> {
    let pre = &weight_names(&[pre])[0];
    let weights_in = norm_in.map(|n| norm_weights(be, n.name)).transpose()?;
    let norm_in = norm_in.zip(weights_in.as_ref()).map(|(n, w)| n.with(w));
    be.linear_mlp((a, pre), x, norm_in, &mlp_layers(layers))
}
