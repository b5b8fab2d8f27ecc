//! A chain of up to three Linear layers on few rows as one dispatch
//! (`shaders/mlp_rows.wgsl`): the decoders' MLPs on their two queries, where each layer
//! alone would be a GEMM dispatch of a few hundred thousand FLOPs.
//!
//! `y = norm_out(act_L(... act_1(norm_in(x) @ W_1^T + b_1) ...) + residual)`:
//! - `x`: [M, K], M <= [`gemm::SKINNY_ROWS`]; `W_l`: [N_l, N_(l-1)] (Linear layout), `b_l`
//!   \[N_l]; `residual` and `y`: [M, N_L] of the output dtype ([`RowMlp::out`]).
//! - Hidden layers are rounded to the output dtype, as each layer's own output would be.
//! - `norm_in` over x's rows (not rounded), or `norm_out` over y's (from f32): each
//!   optional, not both; their weights of the weights' dtype.
//! - [`RowMlp::pre`]: a residual Linear layer first, `h = x + a @ W_p^T + b_p` (the GEMM's
//!   bits), the chain then run on h with h as its residual: a pre-norm block's
//!   cross-attention output projection and its FFN.

use super::activation::Activation;
use super::gemm;
use super::layer_norm::layer_norm_ref;
use super::matmul::{matmul_ref, OutNorm};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, GpuContext, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/mlp_rows.wgsl");
/// Layers one dispatch chains at most (its bindings 2 to 7).
pub const MAX_LAYERS: usize = 3;
/// Rows a workgroup computes at most (`RN`).
const MAX_RN: usize = 8;
/// Bytes of workgroup memory reduce.wgsl's `red` takes beside the two row buffers.
const RED_BYTES: usize = 256 * 4;

/// One layer: `act(h @ w^T + bias)`, `w` [N, K].
#[derive(Clone, Copy, Debug)]
pub struct RowLayer {
    pub w: TensorId,
    pub bias: Option<TensorId>,
    pub act: Activation,
}

/// [`RowMlp::pre`]: `h = x + a @ w^T + bias`, `a` [M, KP], `w` [K, KP], `bias` \[K].
#[derive(Clone, Copy, Debug)]
pub struct RowPre {
    pub a: TensorId,
    pub w: TensorId,
    pub bias: Option<TensorId>,
}

/// What [`mlp_rows`] runs on `x`: its layers, and what comes before and after them.
#[derive(Clone, Debug, Default)]
pub struct RowMlp {
    /// A LayerNorm of x's rows before the first layer.
    pub norm_in: Option<OutNorm>,
    pub layers: Vec<RowLayer>,
    /// Added to the last layer's output.
    pub residual: Option<TensorId>,
    /// A LayerNorm of the output rows.
    pub norm_out: Option<OutNorm>,
    /// The output's and hidden layers' dtype; `None` keeps x's.
    pub out: Option<DType>,
    /// A residual Linear layer before the chain (a pre-norm block's cross-attention output
    /// projection): the chain runs on `h = x + a @ w^T + bias`, x being that layer's
    /// residual, and its last layer adds h (a pre-norm block's FFN). h is rounded to x's
    /// dtype, which the output must have, and computed with the plain GEMM core's
    /// arithmetic in its order: the bits that GEMM stores. Not with `residual`; the last
    /// layer's width is x's.
    pub pre: Option<RowPre>,
}

/// Rows per workgroup for rows of at most `widest` f32 in two buffers of `budget` bytes of
/// workgroup memory, or `None` where one row does not fit.
fn rows_per_group(budget: u32, widest: usize) -> Option<usize> {
    let rows = (budget as usize).saturating_sub(RED_BYTES) / (2 * 4 * widest.max(1));
    (rows >= 1).then(|| rows.min(MAX_RN))
}

/// Whether [`mlp_rows`] runs `m` rows through layers of widths `widths` (x's first) here,
/// and pays: at most [`gemm::SKINNY_ROWS`] rows (its whole-row workgroups read the
/// weights once per few rows), 1 to [`MAX_LAYERS`] layers, the widest row fitting the
/// adapter's workgroup memory twice, and 12 storage buffers.
pub fn fits(ctx: &GpuContext, m: usize, widths: &[usize]) -> bool {
    let widest = widths.iter().copied().max().unwrap_or(0);
    m <= gemm::SKINNY_ROWS
        && (2..=MAX_LAYERS + 1).contains(&widths.len())
        && ctx.limits.max_storage_buffers_per_shader_stage >= 12
        && rows_per_group(ctx.limits.max_compute_workgroup_storage_size, widest).is_some()
}

/// Storage buffers [`RowMlp::pre`] needs bound: bindings 1 to 14.
const PRE_BUFFERS: u32 = 14;

/// Whether the adapter binds the storage buffers a chain with [`RowMlp::pre`] needs.
pub fn pre_fits(ctx: &GpuContext) -> bool {
    ctx.limits.max_storage_buffers_per_shader_stage >= PRE_BUFFERS
}

/// The kernel for `layers` (their activations and biases), dtypes (x, weights, output),
/// norms and residual as flags, the pre-layer's input dtype and bias where there is one,
/// and its row shape.
fn source(
    (tx, tw, ty): (DType, DType, DType),
    acts: &[Activation],
    biases: &[bool],
    (norm_in, norm_out, res): (bool, bool, bool),
    pre: Option<(DType, bool)>,
    (rn, hw): (usize, usize),
) -> ShaderSource {
    let parts = [super::reduce_shader(), super::wg_rows_shader(), SHADER];
    let mut src = ShaderSource::new("mlp_rows", "main", &parts)
        .alias("TX", tx.wgsl())
        .alias("TW", tw.wgsl())
        .alias("TY", ty.wgsl())
        .bool("Y_HALF", ty == DType::F16)
        .u32("LAYERS", acts.len() as u32)
        .bool("NORM_IN", norm_in)
        .bool("NORM_OUT", norm_out)
        .bool("HAS_RES", res || pre.is_some())
        .bool("PRE", pre.is_some())
        .bool("PRE_BIAS", pre.is_some_and(|p| p.1))
        .alias("TP", pre.map_or(DType::F16, |p| p.0).wgsl())
        .u32("RN", rn as u32)
        .u32("HW", hw as u32);
    for l in 0..MAX_LAYERS {
        let act = acts.get(l).copied().unwrap_or_default();
        src = src
            .u32(["ACT0", "ACT1", "ACT2"][l], act.code())
            .bool(["BIAS0", "BIAS1", "BIAS2"][l], biases.get(l) == Some(&true));
    }
    src
}

/// Every variant the model records, and each flag flipped, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let (relu, gelu, none) = (Activation::Relu, Activation::Gelu, Activation::None);
    let mut out = Vec::new();
    for (tx, ty) in [
        (DType::F16, DType::F16),
        (DType::F32, DType::F32),
        (DType::F16, DType::F32),
    ] {
        let types = (tx, DType::F16, ty);
        // The mask embedding, the decoders' FFNs and MLPs.
        out.push(source(
            types,
            &[relu, relu, none],
            &[true; 3],
            (true, false, false),
            None,
            (7, 256),
        ));
        out.push(source(
            types,
            &[relu, none],
            &[true; 2],
            (false, true, true),
            None,
            (1, 1536),
        ));
        out.push(source(
            types,
            &[gelu, none],
            &[true; 2],
            (true, false, true),
            None,
            (1, 1024),
        ));
        // The context decoders' cross-attention projection and MLP.
        out.push(source(
            (ty, DType::F16, ty),
            &[gelu, none],
            &[true; 2],
            (true, false, false),
            Some((tx, true)),
            (1, 1024),
        ));
        out.push(source(
            types,
            &[none],
            &[false],
            (false, false, false),
            Some((tx, false)),
            (8, 64),
        ));
    }
    out
}

/// Records the chain `mlp` on `x` ([M, K]); returns y [M, N_last] of `mlp.out`.
pub fn mlp_rows(pb: &mut PlanBuilder, x: TensorId, mlp: &RowMlp) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let bad = |d: String| shape_err("mlp_rows", format!("x {sx:?}: {d}"));
    let [m, k] = sx[..] else {
        return Err(bad("x must be [M, K]".into()));
    };
    let layers = &mlp.layers;
    if layers.is_empty() || layers.len() > MAX_LAYERS {
        return Err(bad(format!("{} layers (1 to {MAX_LAYERS})", layers.len())));
    }
    if mlp.norm_in.is_some() && mlp.norm_out.is_some() {
        return Err(bad("a norm of the input and of the output together".into()));
    }
    let tw = pb.dtype(layers[0].w);
    let mut widths = vec![k];
    for (i, l) in layers.iter().enumerate() {
        let (sw, prev) = (pb.shape(l.w).to_vec(), widths[i]);
        if sw.len() != 2 || sw[1] != prev || pb.dtype(l.w) != tw {
            return Err(bad(format!(
                "layer {i}: w {sw:?} must be [N, {prev}], {tw:?}"
            )));
        }
        if let Some(b) = l.bias {
            if pb.shape(b) != [sw[0]] || pb.dtype(b) != tw {
                return Err(bad(format!("layer {i}: bias must be [{}], {tw:?}", sw[0])));
            }
        }
        widths.push(sw[0]);
    }
    let n = widths[layers.len()];
    let ty = mlp.out.unwrap_or(pb.dtype(x));
    if let Some(r) = mlp.residual {
        if pb.shape(r) != [m, n] || pb.dtype(r) != ty {
            return Err(bad(format!("the residual must be [{m}, {n}], {ty:?}")));
        }
    }
    if let Some(pre) = &mlp.pre {
        let out = (n, ty, mlp.residual.is_some());
        check_pre(pb, pre, (m, k, pb.dtype(x)), out).map_err(bad)?;
    }
    let norm = mlp.norm_in.or(mlp.norm_out);
    if let Some(o) = norm {
        let len = if mlp.norm_in.is_some() { k } else { n };
        super::check_affine(pb, "mlp_rows", o.gamma, o.beta, len, &sx)?;
        if pb.dtype(o.gamma) != tw {
            return Err(bad(format!("norm weights must be {tw:?} as the layers'")));
        }
    }
    if !fits(pb.ctx(), m, &widths) {
        return Err(bad(format!(
            "rows of widths {widths:?} do not fit one workgroup here (see mlp_rows::fits)"
        )));
    }
    let hw = widths.iter().copied().max().unwrap_or(1);
    let limit = pb.ctx().limits.max_compute_workgroup_storage_size;
    let rn = rows_per_group(limit, hw).expect("fits checked it");
    let label = format!("mlp({}, {} layers)", pb.short(x), layers.len());
    let y = pb.temp(&label, &[m, n], ty);
    let width = |i: usize| widths.get(i + 1).copied().unwrap_or(0) as u32;
    let eps = norm.map_or(0.0, |o| o.eps);
    let mut binds = vec![
        Bind::Params(vec![
            m as u32,
            k as u32,
            width(0),
            width(1),
            width(2),
            eps.to_bits(),
            mlp.pre.map_or(0, |p| pb.shape(p.a)[1] as u32),
        ]),
        Bind::Read(x),
    ];
    for l in 0..MAX_LAYERS {
        let layer = layers.get(l);
        binds.push(layer.map_or(Bind::Unused, |l| Bind::Read(l.w)));
        binds.push(layer.and_then(|l| l.bias).map_or(Bind::Unused, Bind::Read));
    }
    binds.push(mlp.residual.map_or(Bind::Unused, Bind::Read));
    binds.push(Bind::Write(y));
    binds.push(norm.map_or(Bind::Unused, |o| Bind::Read(o.gamma)));
    binds.push(norm.map_or(Bind::Unused, |o| Bind::Read(o.beta)));
    let pre = mlp.pre.as_ref();
    binds.push(pre.map_or(Bind::Unused, |p| Bind::Read(p.a)));
    binds.push(pre.map_or(Bind::Unused, |p| Bind::Read(p.w)));
    binds.push(pre.and_then(|p| p.bias).map_or(Bind::Unused, Bind::Read));
    let acts: Vec<Activation> = layers.iter().map(|l| l.act).collect();
    let biases: Vec<bool> = layers.iter().map(|l| l.bias.is_some()).collect();
    let flags = (
        mlp.norm_in.is_some(),
        mlp.norm_out.is_some(),
        mlp.residual.is_some(),
    );
    let pre = mlp.pre.map(|p| (pb.dtype(p.a), p.bias.is_some()));
    let src = source((pb.dtype(x), tw, ty), &acts, &biases, flags, pre, (rn, hw));
    pb.dispatch(&label, src, binds, [m.div_ceil(rn) as u32, 1, 1])?;
    let pre_flops = mlp.pre.map_or(0, |p| 2 * m * k * pb.shape(p.a)[1]);
    pb.count_flops(2 * m * widths.windows(2).map(|w| w[0] * w[1]).sum::<usize>() + pre_flops);
    Ok(y)
}

/// Checks [`RowMlp::pre`] against x [M, K] of `tx` and the chain's output [M, N] of `ty`
/// (with a residual of its own or not).
fn check_pre(
    pb: &PlanBuilder,
    pre: &RowPre,
    (m, k, tx): (usize, usize, DType),
    (n, ty, residual): (usize, DType, bool),
) -> std::result::Result<(), String> {
    let (sa, sw) = (pb.shape(pre.a), pb.shape(pre.w));
    let tw = pb.dtype(pre.w);
    if !pre_fits(pb.ctx()) {
        return Err(format!(
            "a Linear before the chain needs {PRE_BUFFERS} storage buffers"
        ));
    }
    if sa.len() != 2 || sa[0] != m || sw != [k, sa[1]] {
        return Err(format!(
            "the Linear before the chain: a {sa:?} must be [{m}, KP] and w {sw:?} [{k}, KP]"
        ));
    }
    if pre
        .bias
        .is_some_and(|b| pb.shape(b) != [k] || pb.dtype(b) != tw)
    {
        return Err(format!(
            "the Linear before the chain: bias must be [{k}], {tw:?}"
        ));
    }
    if residual || n != k || ty != tx {
        return Err(format!(
            "after a Linear before the chain, the last layer adds its output: no residual \
             of its own, and {n} columns of {ty:?} as x's {k} of {tx:?}"
        ));
    }
    Ok(())
}

/// The host tensors of one [`RowLayer`] for [`mlp_rows_ref`]: `w`, `bias`, `act`.
pub type RefLayer<'a> = (&'a HostTensor, Option<&'a HostTensor>, Activation);

/// CPU reference of [`mlp_rows`] from the matmul and norm references (in f32 throughout:
/// the GPU's rounding of hidden layers is the GPU's). Norms: (gamma, beta, eps).
pub fn mlp_rows_ref(
    x: &HostTensor,
    norm_in: Option<(&HostTensor, &HostTensor, f32)>,
    layers: &[RefLayer<'_>],
    residual: Option<&HostTensor>,
    norm_out: Option<(&HostTensor, &HostTensor, f32)>,
) -> HostTensor {
    let mut h = match norm_in {
        Some((g, b, eps)) => layer_norm_ref(x, g, b, eps),
        None => x.clone(),
    };
    for (i, (w, bias, act)) in layers.iter().enumerate() {
        let res = residual.filter(|_| i + 1 == layers.len());
        h = matmul_ref(&h, w, true, *bias, *act, res);
    }
    match norm_out {
        Some((g, b, eps)) => layer_norm_ref(&h, g, b, eps),
        None => h,
    }
}

#[cfg(test)]
#[path = "mlp_rows_tests.rs"]
mod tests;
