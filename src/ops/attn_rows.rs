//! A self-attention block on few rows as one dispatch (`shaders/attn_rows.wgsl`): the
//! decoders' self-attention among their two queries, where the q/k/v GEMM, the attention
//! and the output GEMM would each be a dispatch of a few hundred thousand FLOPs.
//!
//! `y = norm_out(residual + attention(q, k, v) @ Wo^T + bo)`, with
//! `q, k, v = (h + pos) @ Wq^T + bq, (h + pos) @ Wk^T + bk, h @ Wv^T + bv`, `h = norm_in(x)`:
//! - `x`, `pos`, `residual` and `y`: [M, W], M <= [`gemm::SKINNY_ROWS`], all M rows in
//!   one workgroup (they attend to each other); `qkv`: [3, W, W] (q, k, v stacked, Linear
//!   layout), its bias [3, W]; `out`: [W, W], its bias [W]; weights of one dtype.
//! - q, k, v and the attention's output are rounded to [`AttnRows::inner`], as the
//!   dispatches they replace store them; `y` is of the residual's dtype.
//! - Heads of W / heads columns, scores `scale q . k` and their softmax in f32, no mask.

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
/// Storage buffers the kernel binds (bindings 1 to 12).
const BUFFERS: u32 = 12;

/// What [`attn_rows`] runs on `x`.
#[derive(Clone, Copy, Debug)]
pub struct AttnRows {
    /// A LayerNorm of x's rows before the projections.
    pub norm_in: Option<OutNorm>,
    /// Added to the (normalised) input of q and k, [M, W].
    pub pos: Option<TensorId>,
    pub qkv: TensorId,
    pub qkv_bias: Option<TensorId>,
    pub heads: usize,
    pub scale: f32,
    pub out: TensorId,
    pub out_bias: Option<TensorId>,
    pub residual: TensorId,
    /// A LayerNorm of the output rows.
    pub norm_out: Option<OutNorm>,
    /// The dtype of q, k, v and the attention's output.
    pub inner: DType,
}

/// Bytes of workgroup memory the kernel takes for `m` rows of width `w` and `heads`.
fn workgroup_bytes(m: usize, w: usize, heads: usize) -> usize {
    4 * (5 * m * w + heads * m * m) + RED_BYTES
}

/// Whether [`attn_rows`] runs `m` rows of width `w` in `heads` heads here: at most
/// [`gemm::SKINNY_ROWS`] rows (one workgroup reads every weight once for all of them),
/// heads that divide the width, its workgroup memory and 12 storage buffers.
pub fn fits(ctx: &GpuContext, m: usize, w: usize, heads: usize) -> bool {
    (1..=gemm::SKINNY_ROWS).contains(&m)
        && heads > 0
        && w % heads == 0
        && ctx.limits.max_storage_buffers_per_shader_stage >= BUFFERS
        && workgroup_bytes(m, w, heads) <= ctx.limits.max_compute_workgroup_storage_size as usize
}

/// The kernel for dtypes `(x, pos, inner, y, weights)`, rows, width and heads, and its
/// flags `(pos, qkv bias, out bias, norm_in, norm_out)`.
fn source(
    (tx, tp, ti, ty, tw): (DType, DType, DType, DType, DType),
    (m, w, heads): (usize, usize, usize),
    (pos, qkv_bias, out_bias, norm_in, norm_out): (bool, bool, bool, bool, bool),
) -> ShaderSource {
    let parts = [super::reduce_shader(), super::wg_rows_shader(), SHADER];
    ShaderSource::new("attn_rows", "main", &parts)
        .alias("TX", tx.wgsl())
        .alias("TP", tp.wgsl())
        .alias("TI", ti.wgsl())
        .alias("TY", ty.wgsl())
        .alias("TW", tw.wgsl())
        .u32("RN", m as u32)
        .u32("W", w as u32)
        .u32("HEADS", heads as u32)
        .bool("HAS_POS", pos)
        .bool("QKV_BIAS", qkv_bias)
        .bool("OUT_BIAS", out_bias)
        .bool("NORM_IN", norm_in)
        .bool("NORM_OUT", norm_out)
}

/// Every variant the model records, and each flag flipped, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let (f16, f32) = (DType::F16, DType::F32);
    let mut out = Vec::new();
    for t in [f16, f32] {
        // The mask decoder's (pos, biases, post-norm), the context decoders' (pre-norm,
        // no q/k/v bias), and an odd shape with everything.
        out.push(source(
            (t, f16, t, t, f16),
            (2, 256, 8),
            (true, true, true, false, true),
        ));
        out.push(source(
            (t, f16, t, t, f16),
            (2, 256, 8),
            (false, false, true, true, false),
        ));
        out.push(source(
            (t, f16, t, t, f16),
            (5, 300, 6),
            (true, true, true, true, true),
        ));
    }
    out.push(source(
        (f32, f16, f16, f32, f16),
        (1, 64, 1),
        (false, false, false, false, false),
    ));
    out
}

/// Records the block `a` on `x` ([M, W]); returns y [M, W] of the residual's dtype.
pub fn attn_rows(pb: &mut PlanBuilder, x: TensorId, a: &AttnRows) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let bad = |d: String| shape_err("attn_rows", format!("x {sx:?}: {d}"));
    let [m, w] = sx[..] else {
        return Err(bad("x must be [M, W]".into()));
    };
    let tw = pb.dtype(a.qkv);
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
    if let Some(p) = a.pos {
        if pb.shape(p) != [m, w] {
            return Err(bad(format!("pos must be [{m}, {w}]")));
        }
    }
    let ty = pb.dtype(a.residual);
    if pb.shape(a.residual) != [m, w] {
        return Err(bad(format!("the residual must be [{m}, {w}]")));
    }
    for o in a.norm_in.iter().chain(&a.norm_out) {
        super::check_affine(pb, "attn_rows", o.gamma, o.beta, w, &sx)?;
        if pb.dtype(o.gamma) != tw || pb.dtype(o.beta) != tw {
            return Err(bad(format!("norm weights must be {tw:?} as the layers'")));
        }
    }
    if !fits(pb.ctx(), m, w, a.heads) {
        return Err(bad(format!(
            "{m} rows of {w} in {} heads do not fit one workgroup here (see attn_rows::fits)",
            a.heads
        )));
    }
    let label = format!("attn_rows({}, {} heads)", pb.short(x), a.heads);
    let y = pb.temp(&label, &[m, w], ty);
    let eps = |n: Option<OutNorm>| n.map_or(0.0, |o| o.eps).to_bits();
    let read = |t: Option<TensorId>| t.map_or(Bind::Unused, Bind::Read);
    let binds = vec![
        Bind::Params(vec![eps(a.norm_in), eps(a.norm_out), a.scale.to_bits()]),
        Bind::Read(x),
        read(a.pos),
        Bind::Read(a.qkv),
        read(a.qkv_bias),
        Bind::Read(a.out),
        read(a.out_bias),
        Bind::Read(a.residual),
        Bind::Write(y),
        read(a.norm_in.map(|o| o.gamma)),
        read(a.norm_in.map(|o| o.beta)),
        read(a.norm_out.map(|o| o.gamma)),
        read(a.norm_out.map(|o| o.beta)),
    ];
    let tp = a.pos.map_or(tw, |p| pb.dtype(p));
    let types = (pb.dtype(x), tp, a.inner, ty, tw);
    let flags = (
        a.pos.is_some(),
        a.qkv_bias.is_some(),
        a.out_bias.is_some(),
        a.norm_in.is_some(),
        a.norm_out.is_some(),
    );
    let src = source(types, (m, w, a.heads), flags);
    pb.dispatch(&label, src, binds, [1, 1, 1])?;
    // The projections (2 per multiply-add), and the attention counted as its own op is.
    pb.count_flops(2 * m * w * 4 * w + 4 * m * m * w);
    Ok(y)
}

/// The host tensors of [`attn_rows_ref`]: the stacked q, k, v weights [3, W, W] and
/// biases [3, W], the output layer's, and norms as (gamma, beta, eps).
pub struct RefBlock<'a> {
    pub norm_in: Option<(&'a HostTensor, &'a HostTensor, f32)>,
    pub pos: Option<&'a HostTensor>,
    pub qkv: &'a HostTensor,
    pub qkv_bias: Option<&'a HostTensor>,
    pub heads: usize,
    pub scale: f32,
    pub out: &'a HostTensor,
    pub out_bias: Option<&'a HostTensor>,
    pub residual: &'a HostTensor,
    pub norm_out: Option<(&'a HostTensor, &'a HostTensor, f32)>,
}

/// CPU reference of [`attn_rows`] from the matmul, attention and norm references (in f32
/// throughout: the GPU's rounding of q, k, v and o is the GPU's).
pub fn attn_rows_ref(x: &HostTensor, a: &RefBlock<'_>) -> HostTensor {
    let w = x.shape[1];
    let h = match a.norm_in {
        Some((g, b, eps)) => layer_norm_ref(x, g, b, eps),
        None => x.clone(),
    };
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
    let none = Activation::None;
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
    let y = matmul_ref(&o, a.out, true, a.out_bias, none, Some(a.residual));
    match a.norm_out {
        Some((g, b, eps)) => layer_norm_ref(&y, g, b, eps),
        None => y,
    }
}

#[cfg(test)]
#[path = "attn_rows_tests.rs"]
mod tests;
