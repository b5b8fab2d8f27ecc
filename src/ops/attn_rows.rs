//! A self-attention block on few rows as one dispatch (`shaders/attn_rows.wgsl`), with
//! the Linear layer before it and the FFN after it where a post-norm decoder has them:
//! the decoders' self-attention among their two queries, where each of the GEMMs, the
//! attention and the FFN would be a dispatch of a few hundred thousand FLOPs.
//!
//! - `u = x`, or `u = norm_pre(x @ Wp^T + bp + pre.residual)` ([`AttnRows::pre`]);
//! - `z = norm_out(u + attention(q, k, v) @ Wo^T + bo)`, with
//!   `q, k, v = (h + pos) @ Wq^T + bq, (h + pos) @ Wk^T + bk, h @ Wv^T + bv`,
//!   `h = norm_in(u)`;
//! - `y = z`, or `y = norm_ffn(z + act(z @ W1^T + b1) @ W2^T + b2)` ([`AttnRows::ffn`]).
//!
//! Shapes: `x`, `pos`, `pre.residual` and `y`: [M, W], M <= [`gemm::SKINNY_ROWS`], all M
//! rows in one workgroup (they attend to each other); `qkv`: [3, W, W] (q, k, v stacked,
//! Linear layout), its bias [3, W]; `out` and `pre.w`: [W, W], biases \[W]; `ffn.fc1`
//! [F, W], `ffn.fc2` [W, F]; weights of one dtype.
//! q, k, v and the attention's output are rounded to [`AttnRows::inner`], u, z and the
//! FFN's hidden rows to `y`'s dtype ([`AttnRows::out`]), as the dispatches they replace
//! store them. Heads of W / heads columns, scores `scale q . k` and their softmax in f32,
//! no mask.

use super::attention::attention_ref;
use super::gemm;
use super::layer_norm::layer_norm_ref;
use super::matmul::{matmul_ref, OutNorm};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, GpuContext, PlanBuilder, ShaderSource, TensorId};
use crate::ops::activation::Activation;
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/attn_rows.wgsl");
/// Bytes of workgroup memory reduce.wgsl's `red` takes beside the rows.
const RED_BYTES: usize = 256 * 4;
/// Storage buffers the kernel binds (bindings 1 to 22).
const BUFFERS: u32 = 22;

/// The Linear layer [`AttnRows::pre`] runs first: `norm(x @ w^T + bias + residual)`.
#[derive(Clone, Copy, Debug)]
pub struct PreLayer {
    pub w: TensorId,
    pub bias: Option<TensorId>,
    pub residual: TensorId,
    pub norm: OutNorm,
}

/// The FFN [`AttnRows::ffn`] runs last: `norm(z + act(z @ fc1^T + b1) @ fc2^T + b2)`.
#[derive(Clone, Copy, Debug)]
pub struct FfnTail {
    pub fc1: TensorId,
    pub fc1_bias: TensorId,
    pub act: Activation,
    pub fc2: TensorId,
    pub fc2_bias: TensorId,
    pub norm: OutNorm,
}

/// What [`attn_rows`] runs on `x`.
#[derive(Clone, Copy, Debug)]
pub struct AttnRows {
    /// A Linear layer (a cross-attention's output projection) before the block.
    pub pre: Option<PreLayer>,
    /// A LayerNorm of the block's input before the projections.
    pub norm_in: Option<OutNorm>,
    /// Added to the (normalised) input of q and k, [M, W].
    pub pos: Option<TensorId>,
    pub qkv: TensorId,
    pub qkv_bias: Option<TensorId>,
    pub heads: usize,
    pub scale: f32,
    pub out: TensorId,
    pub out_bias: Option<TensorId>,
    /// A LayerNorm of the block's output rows.
    pub norm_out: Option<OutNorm>,
    pub ffn: Option<FfnTail>,
    /// The dtype of q, k, v and the attention's output.
    pub inner: DType,
    /// The dtype of y and of the rows between the layers (u, z, the FFN's hidden rows).
    pub out_dtype: DType,
}

/// Bytes of workgroup memory the kernel takes for `m` rows of width `w`, `heads` and an
/// FFN `fw` wide (0 without).
fn workgroup_bytes(m: usize, w: usize, heads: usize, fw: usize) -> usize {
    4 * (6 * m * w + heads * m * m + m * fw.max(1)) + RED_BYTES
}

/// Whether [`attn_rows`] runs `m` rows of width `w` in `heads` heads, with an FFN `fw`
/// wide (0 without), here: at most [`gemm::SKINNY_ROWS`] rows (one workgroup reads every
/// weight once for all of them), heads that divide the width, its workgroup memory and
/// 22 storage buffers.
pub fn fits(ctx: &GpuContext, m: usize, w: usize, heads: usize, fw: usize) -> bool {
    (1..=gemm::SKINNY_ROWS).contains(&m)
        && heads > 0
        && w.is_multiple_of(heads)
        && ctx.limits.max_storage_buffers_per_shader_stage >= BUFFERS
        && workgroup_bytes(m, w, heads, fw)
            <= ctx.limits.max_compute_workgroup_storage_size as usize
}

/// Flags of one kernel: the pre layer (and its bias), pos, q/k/v and output biases,
/// norm_in, norm_out, and the FFN's activation.
#[derive(Clone, Copy, Default)]
struct Flags {
    pre: Option<bool>,
    pos: bool,
    qkv_bias: bool,
    out_bias: bool,
    norm_in: bool,
    norm_out: bool,
    ffn: Option<Activation>,
}

/// The kernel for dtypes `(x, pos, inner, y, weights)`, rows, width, heads and FFN width.
fn source(
    (tx, tp, ti, ty, tw): (DType, DType, DType, DType, DType),
    (m, w, heads, fw): (usize, usize, usize, usize),
    f: Flags,
) -> ShaderSource {
    let parts = [super::reduce_shader(), super::wg_rows_shader(), SHADER];
    ShaderSource::new("attn_rows", "main", &parts)
        .alias("TX", tx.wgsl())
        .alias("TP", tp.wgsl())
        .alias("TI", ti.wgsl())
        .alias("TY", ty.wgsl())
        .bool("I_HALF", ti == DType::F16)
        .bool("Y_HALF", ty == DType::F16)
        .alias("TW", tw.wgsl())
        .u32("RN", m as u32)
        .u32("W", w as u32)
        .u32("HEADS", heads as u32)
        .u32("FW", fw.max(1) as u32)
        .u32("FFN_ACT", f.ffn.unwrap_or_default().code())
        .bool("HAS_PRE", f.pre.is_some())
        .bool("PRE_BIAS", f.pre == Some(true))
        .bool("HAS_POS", f.pos)
        .bool("QKV_BIAS", f.qkv_bias)
        .bool("OUT_BIAS", f.out_bias)
        .bool("NORM_IN", f.norm_in)
        .bool("NORM_OUT", f.norm_out)
        .bool("HAS_FFN", f.ffn.is_some())
}

/// Every variant the model records, and each flag flipped, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let (f16, f32) = (DType::F16, DType::F32);
    // The mask decoder's (pre layer, pos, biases, post-norm, FFN), the context decoders'
    // (pre-norm, no q/k/v bias), and everything at an odd shape.
    let mask = Flags {
        pre: Some(true),
        pos: true,
        qkv_bias: true,
        out_bias: true,
        norm_out: true,
        ffn: Some(Activation::Relu),
        ..Flags::default()
    };
    let context = Flags {
        out_bias: true,
        norm_in: true,
        ..Flags::default()
    };
    let all = Flags {
        norm_in: true,
        ffn: Some(Activation::Gelu),
        ..mask
    };
    let mut out = Vec::new();
    for t in [f16, f32] {
        out.push(source((t, f16, t, t, f16), (2, 256, 8, 1536), mask));
        out.push(source((t, f16, t, t, f16), (2, 256, 4, 0), context));
        out.push(source((t, f16, t, t, f16), (5, 300, 6, 37), all));
    }
    out.push(source(
        (f32, f16, f16, f32, f16),
        (1, 64, 1, 0),
        Flags::default(),
    ));
    out
}

/// Records the block `a` on `x` ([M, W]); returns y [M, W] of `a.out_dtype`.
pub fn attn_rows(pb: &mut PlanBuilder, x: TensorId, a: &AttnRows) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let bad = |d: String| shape_err("attn_rows", format!("x {sx:?}: {d}"));
    let [m, w] = sx[..] else {
        return Err(bad("x must be [M, W]".into()));
    };
    let tw = pb.dtype(a.qkv);
    let ty = a.out_dtype;
    let expect = |pb: &PlanBuilder, id: TensorId, shape: &[usize], what: &str| {
        if pb.shape(id) != shape || pb.dtype(id) != tw {
            return Err(bad(format!("{what} must be {shape:?}, {tw:?}")));
        }
        Ok(())
    };
    expect(pb, a.qkv, &[3, w, w], "the stacked q, k, v weights")?;
    expect(pb, a.out, &[w, w], "the output weights")?;
    if let Some(b) = a.qkv_bias {
        expect(pb, b, &[3, w], "the q, k, v biases")?;
    }
    if let Some(b) = a.out_bias {
        expect(pb, b, &[w], "the output bias")?;
    }
    let fw = a.ffn.map_or(0, |f| pb.shape(f.fc1)[0]);
    if let Some(f) = a.ffn {
        expect(pb, f.fc1, &[fw, w], "the FFN's first weights")?;
        expect(pb, f.fc1_bias, &[fw], "the FFN's first bias")?;
        expect(pb, f.fc2, &[w, fw], "the FFN's second weights")?;
        expect(pb, f.fc2_bias, &[w], "the FFN's second bias")?;
    }
    if let Some(l) = a.pre {
        expect(pb, l.w, &[w, w], "the pre layer's weights")?;
        if let Some(b) = l.bias {
            expect(pb, b, &[w], "the pre layer's bias")?;
        }
        if pb.shape(l.residual) != [m, w] || pb.dtype(l.residual) != ty {
            return Err(bad(format!(
                "the pre layer's residual must be [{m}, {w}], {ty:?}"
            )));
        }
    } else if pb.dtype(x) != ty {
        return Err(bad(format!("x is the residual: it must be {ty:?}")));
    }
    if let Some(p) = a.pos {
        if pb.shape(p) != [m, w] {
            return Err(bad(format!("pos must be [{m}, {w}]")));
        }
    }
    let norms = [
        a.pre.map(|l| l.norm),
        a.norm_in,
        a.norm_out,
        a.ffn.map(|f| f.norm),
    ];
    for o in norms.iter().flatten() {
        super::check_affine(pb, "attn_rows", o.gamma, o.beta, w, &sx)?;
        if pb.dtype(o.gamma) != tw || pb.dtype(o.beta) != tw {
            return Err(bad(format!("norm weights must be {tw:?} as the layers'")));
        }
    }
    if !fits(pb.ctx(), m, w, a.heads, fw) {
        return Err(bad(format!(
            "{m} rows of {w} in {} heads (FFN {fw}) do not fit one workgroup here \
             (see attn_rows::fits)",
            a.heads
        )));
    }
    let label = format!("attn_rows({}, {} heads)", pb.short(x), a.heads);
    let y = pb.temp(&label, &[m, w], ty);
    let eps = |n: Option<OutNorm>| n.map_or(0.0, |o| o.eps).to_bits();
    let read = |t: Option<TensorId>| t.map_or(Bind::Unused, Bind::Read);
    let mut binds = vec![
        Bind::Params(vec![
            eps(norms[0]),
            eps(norms[1]),
            eps(norms[2]),
            eps(norms[3]),
            a.scale.to_bits(),
        ]),
        Bind::Read(x),
        read(a.pos),
        Bind::Read(a.qkv),
        read(a.qkv_bias),
        Bind::Read(a.out),
        read(a.out_bias),
        Bind::Write(y),
    ];
    for n in [a.norm_in, a.norm_out] {
        binds.extend([read(n.map(|o| o.gamma)), read(n.map(|o| o.beta))]);
    }
    let pre = a.pre;
    binds.extend([
        read(pre.map(|l| l.w)),
        read(pre.and_then(|l| l.bias)),
        read(pre.map(|l| l.residual)),
        read(pre.map(|l| l.norm.gamma)),
        read(pre.map(|l| l.norm.beta)),
    ]);
    let ffn = a.ffn;
    binds.extend([
        read(ffn.map(|f| f.fc1)),
        read(ffn.map(|f| f.fc1_bias)),
        read(ffn.map(|f| f.fc2)),
        read(ffn.map(|f| f.fc2_bias)),
        read(ffn.map(|f| f.norm.gamma)),
        read(ffn.map(|f| f.norm.beta)),
    ]);
    let tp = a.pos.map_or(tw, |p| pb.dtype(p));
    let types = (pb.dtype(x), tp, a.inner, ty, tw);
    let flags = Flags {
        pre: pre.map(|l| l.bias.is_some()),
        pos: a.pos.is_some(),
        qkv_bias: a.qkv_bias.is_some(),
        out_bias: a.out_bias.is_some(),
        norm_in: a.norm_in.is_some(),
        norm_out: a.norm_out.is_some(),
        ffn: ffn.map(|f| f.act),
    };
    let src = source(types, (m, w, a.heads, fw), flags);
    pb.dispatch(&label, src, binds, [1, 1, 1])?;
    // The layers (2 per multiply-add), and the attention counted as its own op is.
    let layers = 4 * w * w + if pre.is_some() { w * w } else { 0 } + 2 * w * fw;
    pb.count_flops(2 * m * layers + 4 * m * m * w);
    Ok(y)
}

/// The host tensors of [`attn_rows_ref`], as [`AttnRows`]'s: the stacked q, k, v weights
/// [3, W, W] and biases [3, W], the output layer's, the pre layer and the FFN.
pub struct RefBlock<'a> {
    pub pre: Option<RefPre<'a>>,
    pub norm_in: Option<RefNorm<'a>>,
    pub pos: Option<&'a HostTensor>,
    pub qkv: &'a HostTensor,
    pub qkv_bias: Option<&'a HostTensor>,
    pub heads: usize,
    pub scale: f32,
    pub out: &'a HostTensor,
    pub out_bias: Option<&'a HostTensor>,
    pub norm_out: Option<RefNorm<'a>>,
    pub ffn: Option<RefFfn<'a>>,
}

/// A norm's (gamma, beta, eps) for [`attn_rows_ref`].
pub type RefNorm<'a> = (&'a HostTensor, &'a HostTensor, f32);
/// The pre layer's (w, bias, residual, norm) for [`attn_rows_ref`].
pub type RefPre<'a> = (
    &'a HostTensor,
    Option<&'a HostTensor>,
    &'a HostTensor,
    RefNorm<'a>,
);
/// The FFN's (fc1, b1, act, fc2, b2, norm) for [`attn_rows_ref`].
pub type RefFfn<'a> = (
    &'a HostTensor,
    &'a HostTensor,
    Activation,
    &'a HostTensor,
    &'a HostTensor,
    RefNorm<'a>,
);

/// CPU reference of [`attn_rows`] from the matmul, attention and norm references (in f32
/// throughout: the GPU's rounding of the rows between its layers is the GPU's).
pub fn attn_rows_ref(x: &HostTensor, a: &RefBlock<'_>) -> HostTensor {
    let w = x.shape[1];
    let none = Activation::None;
    let normed = |t: HostTensor, n: Option<RefNorm<'_>>| match n {
        Some((g, b, eps)) => layer_norm_ref(&t, g, b, eps),
        None => t,
    };
    let u = match a.pre {
        Some((pw, pb, res, n)) => normed(matmul_ref(x, pw, true, pb, none, Some(res)), Some(n)),
        None => x.clone(),
    };
    let h = normed(u.clone(), a.norm_in);
    let plus_pos = match a.pos {
        Some(p) => HostTensor::new(
            &h.shape,
            h.data.iter().zip(&p.data).map(|(a, b)| a + b).collect(),
        ),
        None => h.clone(),
    };
    let plane = |t: &HostTensor, i: usize, shape: &[usize]| {
        let n: usize = shape.iter().product();
        HostTensor::new(shape, t.data[i * n..(i + 1) * n].to_vec())
    };
    let proj = |i: usize, input: &HostTensor| {
        let b = a.qkv_bias.map(|b| plane(b, i, &[w]));
        matmul_ref(
            input,
            &plane(a.qkv, i, &[w, w]),
            true,
            b.as_ref(),
            none,
            None,
        )
    };
    let (q, k, v) = (proj(0, &plus_pos), proj(1, &plus_pos), proj(2, &h));
    let o = attention_ref(&q, &k, &v, a.heads, a.scale, None);
    let z = normed(
        matmul_ref(&o, a.out, true, a.out_bias, none, Some(&u)),
        a.norm_out,
    );
    match a.ffn {
        Some((fc1, b1, act, fc2, b2, n)) => {
            let f = matmul_ref(&z, fc1, true, Some(b1), act, None);
            normed(matmul_ref(&f, fc2, true, Some(b2), none, Some(&z)), Some(n))
        }
        None => z,
    }
}

#[cfg(test)]
#[path = "attn_rows_tests.rs"]
mod tests;
