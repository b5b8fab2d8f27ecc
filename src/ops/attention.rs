//! Fused multi-head attention with online softmax; the [Nq, Nk] scores never exist in
//! memory.
//!
//! - `q`: [Nq, heads * head_dim]; `k`, `v`: [Nk, heads * head_dim]; output like `q` (shape
//!   and dtype). q and k/v may differ in dtype (f16 or f32); the mask is f16 or f32.
//!   Head h is columns `h * head_dim ..`, as the projections write them.
//! - `mask` (optional): [Nq, Nk], a value > 0.5 hides the key, as PyTorch's boolean
//!   `attn_mask` (True = not allowed). A query whose keys are all hidden attends to every
//!   key: Mask2Former's rule for empty predicted masks.
//! - Four kernels: `Rows` (one query per invocation; many queries, or few keys), `Tiled`
//!   (flash attention on the GEMM core's register blocking; many queries at head dim 32 or
//!   64), `Split` (one query per workgroup, keys shared out; few queries against many keys,
//!   as the mask decoder's 2 queries against 16384 keys) and `Coop` (flash attention on
//!   cooperative matrices, many queries, where the adapter has them).
//! - [`attention_with_stats`]: at head dim 64, every kernel but `Split` can also write
//!   the statistics of its output rows per head (`shaders/attention_stats.wgsl`), which
//!   the GEMM reading the output normalises it from (EVA02's inner_attn_ln before proj).
//! - [`projected_attention`] (attention_proj.rs): the split kernel computing its queries
//!   from their Linear layer's input, the decoders' cross-attention of a few queries.

use super::reduce_shader;
use super::rows::{dot, for_each_row};
use crate::error::{shape_err, Result};
use crate::gpu::coop::CoopShape;
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/attention.wgsl");
const COOP_SHADER: &str = include_str!("../../shaders/attention_coop.wgsl");
const TILED_SHADER: &str = include_str!("../../shaders/attention_tiled.wgsl");
const STATS_SHADER: &str = include_str!("../../shaders/attention_stats.wgsl");
const NO_STATS_SHADER: &str = include_str!("../../shaders/attention_no_stats.wgsl");
const Q_SHADER: &str = include_str!("../../shaders/attention_q.wgsl");

#[path = "attention_proj.rs"]
mod proj;
pub use proj::{projected_attention, projected_fits, QueryInput, QueryProj};

/// Largest head dimension the kernels hold in registers.
pub const MAX_HEAD_DIM: usize = 128;

/// Which attention kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Kernel {
    /// `Split` for at most [`SPLIT_MAX_QUERIES`] queries; else `Rows` for at most
    /// [`ROWS_MAX_KEYS`] keys; else `Coop` where the adapter has cooperative matrices and
    /// a tile that divides the head dim; else `Tiled` where it covers the head dim and the
    /// workgroup memory suffices, on adapters where rows is not the faster one (Mesa 26's
    /// lavapipe and later); else `Rows`.
    #[default]
    Auto,
    Rows,
    /// Flash attention on the plain path (`shaders/attention_tiled.wgsl`): 64 queries per
    /// workgroup, every key and score read from workgroup memory serving 8 products, as
    /// the tiled GEMM's register blocks do. Head dim 32 or 64.
    Tiled,
    /// `Tiled`, with the reads that a row of 8 invocations shares (Q, and S and P) going
    /// once per 8-wide subgroup and broadcast (`shaders/rows8_broadcast.wgsl`), which
    /// `Auto` takes instead of `Tiled` where subgroups are exactly 8 wide
    /// (`gemm::shares_rows8`).
    TiledBroadcast,
    Split,
    /// Flash attention on cooperative matrices (`shaders/attention_coop.wgsl`): CS
    /// queries per workgroup, keys and values streamed through workgroup memory as f16
    /// (f32 inputs are rounded there once).
    Coop(CoopShape),
}

/// Largest head dimension the cooperative kernel stages in workgroup memory.
pub const COOP_MAX_HEAD_DIM: usize = 64;

/// Whether the cooperative kernel covers this head dim with tile `c`.
fn coop_fits(c: CoopShape, head_dim: usize) -> bool {
    head_dim <= COOP_MAX_HEAD_DIM
        && head_dim.is_multiple_of(c.size as usize)
        && c.size <= 2 * c.subgroup
}

/// Workgroup memory of the tiled kernel at this head dim, or `None` where it does not
/// cover it: Q [64, head_dim], K or V [32, head_dim] and S [64, 32], all f32.
fn tiled_bytes(head_dim: usize) -> Option<u32> {
    matches!(head_dim, 32 | 64).then(|| ((64 + 32) * head_dim + 64 * 32) as u32 * 4)
}

/// Up to this many queries, `Auto` picks the split kernel.
pub const SPLIT_MAX_QUERIES: usize = 16;

/// Up to this many keys (and more than [`SPLIT_MAX_QUERIES`] queries), `Auto` picks the
/// rows kernel on every adapter. The tiled and cooperative kernels take keys 32 at a time
/// and pay for the whole block however few keys fill it; rows pays per key. At the pixel
/// decoder's cross-attention to the text (5376 queries, 2 keys, 8 heads of 32) rows took
/// 36.5 ms against 105 for the broadcast tiled kernel on Mesa 22.3's lavapipe, and 4.6
/// against 59 for the cooperative one on Mesa 26's; at 8 keys the first pair was even (101
/// against 107), at 4 keys 57 against 109.
pub const ROWS_MAX_KEYS: usize = 4;

/// Options of [`attention`].
#[derive(Clone, Copy, Debug)]
pub struct Attention {
    pub heads: usize,
    /// Multiplies q . k; usually head_dim^-0.5.
    pub scale: f32,
    pub mask: Option<TensorId>,
    pub kernel: Kernel,
}

/// Element types of one attention: q and the output, k and v, the mask.
#[derive(Clone, Copy)]
struct Types {
    q: DType,
    kv: DType,
    mask: DType,
}

/// The kernel, writing its output rows' statistics where `stats` (binding 6), its
/// queries read as stored unless `proj` computes them (the split kernel only).
fn source(
    kernel: Kernel,
    head_dim: usize,
    has_mask: bool,
    t: Types,
    stats: bool,
    proj: Option<proj::Defines>,
) -> ShaderSource {
    let src = match kernel {
        Kernel::Split => ShaderSource::new("attention", "attn_split", &[reduce_shader(), SHADER]),
        Kernel::Coop(c) => c.define(ShaderSource::new(
            "attention",
            "attn_coop",
            &[reduce_shader(), SHADER, COOP_SHADER],
        )),
        Kernel::Tiled | Kernel::TiledBroadcast => {
            let rows8 = match kernel {
                Kernel::TiledBroadcast => super::gemm::ROWS8_BROADCAST,
                _ => super::gemm::ROWS8_NONE,
            };
            ShaderSource::new(
                "attention",
                "attn_tiled",
                &[reduce_shader(), SHADER, TILED_SHADER, rows8],
            )
        }
        _ => ShaderSource::new("attention", "attn_rows", &[reduce_shader(), SHADER]),
    };
    let src = src.part(if stats { STATS_SHADER } else { NO_STATS_SHADER });
    let src = match proj {
        Some(d) => d.define(src),
        None => src.part(Q_SHADER),
    };
    src.u32("HEAD_DIM", head_dim as u32)
        .bool("HAS_MASK", has_mask)
        .alias("TQ", t.q.wgsl())
        .bool("Q_HALF", t.q == DType::F16)
        .alias("TKV", t.kv.wgsl())
        .alias("TM", t.mask.wgsl())
}

/// Every variant the model uses (head dims 16, 32, 64), for shader validation: f16
/// everywhere, and the f32 queries, keys and masks of the decoder's f32 steps.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut v = Vec::new();
    for kernel in [Kernel::Rows, Kernel::Split] {
        for hd in [16, 32, 48, 64, MAX_HEAD_DIM] {
            for mask in [false, true] {
                for q in ts {
                    for kv in ts {
                        for m in if mask { &ts[..] } else { &ts[..1] } {
                            let t = Types { q, kv, mask: *m };
                            v.push(source(kernel, hd, mask, t, false, None));
                            if tiled_bytes(hd).is_some() && kernel == Kernel::Rows {
                                v.push(source(Kernel::Tiled, hd, mask, t, false, None));
                                let tb = Kernel::TiledBroadcast;
                                v.push(source(tb, hd, mask, t, false, None));
                            }
                        }
                    }
                }
            }
        }
    }
    // With statistics, at the one head dim that has them.
    for kernel in [Kernel::Rows, Kernel::Tiled, Kernel::TiledBroadcast] {
        for t in ts {
            let t = Types {
                q: t,
                kv: t,
                mask: DType::F16,
            };
            v.push(source(kernel, STATS_HEAD_DIM, false, t, true, None));
        }
    }
    // Cooperative (q, k, v of either dtype, staged as f16), at lavapipe's and NVIDIA's
    // shapes.
    for c in [
        CoopShape {
            size: 8,
            subgroup: 8,
        },
        CoopShape {
            size: 16,
            subgroup: 32,
        },
    ] {
        for hd in [16, 32, 64] {
            for mask in [false, true] {
                for t in [DType::F16, DType::F32] {
                    if coop_fits(c, hd) {
                        let t = Types {
                            q: t,
                            kv: t,
                            mask: DType::F16,
                        };
                        v.push(source(Kernel::Coop(c), hd, mask, t, false, None));
                        if hd == STATS_HEAD_DIM {
                            v.push(source(Kernel::Coop(c), hd, mask, t, true, None));
                        }
                    }
                }
            }
        }
    }
    v.extend(proj::shader_variants());
    v
}

/// Whether the tiled kernel covers this head dim on the plan's adapter.
fn tiled_fits(pb: &PlanBuilder, head_dim: usize) -> bool {
    tiled_bytes(head_dim).is_some_and(|b| b <= pb.ctx().limits.max_compute_workgroup_storage_size)
}

/// Whether `Auto` prefers the rows kernel to the tiled one on the plain path: on Mesa 26's
/// llvmpipe, where a load that every invocation of a SIMD group shares is one load (rows
/// reads every key that way), rows ran 2.6 times as fast as tiled at EVA02's shape; on
/// Mesa 22.3's, where every load is a per-lane gather, tiled ran 1.65 times as fast
/// (`cargo bench --bench kernels attention`). Releases in between are unmeasured and get
/// tiled.
fn rows_preferred(pb: &PlanBuilder) -> bool {
    pb.ctx().mesa_version().is_some_and(|v| v >= (26, 0))
}

/// The tiled kernel for this adapter: `TiledBroadcast` where subgroups are 8 wide.
fn tiled(pb: &PlanBuilder) -> Kernel {
    match super::gemm::shares_rows8(pb.ctx()) {
        true => Kernel::TiledBroadcast,
        false => Kernel::Tiled,
    }
}

/// The kernel `kernel` resolves to for `nq` queries against `nk` keys at `head_dim`, or
/// why it cannot run.
fn pick(
    pb: &PlanBuilder,
    kernel: Kernel,
    (nq, nk): (usize, usize),
    head_dim: usize,
) -> std::result::Result<Kernel, String> {
    Ok(match kernel {
        Kernel::Auto if nq <= SPLIT_MAX_QUERIES => Kernel::Split,
        Kernel::Auto if nk <= ROWS_MAX_KEYS => Kernel::Rows,
        Kernel::Auto => match pb.ctx().coop {
            Some(c) if coop_fits(c, head_dim) => Kernel::Coop(c),
            _ if tiled_fits(pb, head_dim) && !rows_preferred(pb) => tiled(pb),
            _ => Kernel::Rows,
        },
        Kernel::Coop(c) if !coop_fits(c, head_dim) => {
            return Err(format!(
                "the cooperative kernel needs head_dim a multiple of {} up to {COOP_MAX_HEAD_DIM}",
                c.size
            ))
        }
        Kernel::TiledBroadcast if !super::gemm::shares_rows8(pb.ctx()) => {
            return Err("the broadcast tiled kernel needs subgroups exactly 8 wide".into())
        }
        Kernel::Tiled | Kernel::TiledBroadcast if !tiled_fits(pb, head_dim) => {
            return Err(match tiled_bytes(head_dim) {
                None => "the tiled kernel covers head_dim 32 and 64 only".into(),
                Some(b) => format!(
                    "the tiled kernel needs {b} B of workgroup memory at head_dim {head_dim}; \
                     the adapter has {} B",
                    pb.ctx().limits.max_compute_workgroup_storage_size
                ),
            })
        }
        k => k,
    })
}

/// The head dim at which the kernels write statistics: one head is one 64-column tile of
/// the partials [`crate::ops::matmul::RowNorm::partials`] reads.
pub const STATS_HEAD_DIM: usize = 64;

/// Whether [`attention_with_stats`] runs `nq` queries against `nk` keys in heads of
/// `head_dim` with `kernel` here: head dim [`STATS_HEAD_DIM`], and a kernel other than
/// `Split` (of few queries, whose norms the GEMM computes itself).
pub fn stats_fit(
    pb: &PlanBuilder,
    kernel: Kernel,
    (nq, nk): (usize, usize),
    head_dim: usize,
) -> bool {
    head_dim == STATS_HEAD_DIM
        && pb.ctx().limits.max_storage_buffers_per_shader_stage >= 6
        && pick(pb, kernel, (nq, nk), head_dim).is_ok_and(|k| k != Kernel::Split)
}

/// Records `softmax(q k^T * scale, mask) v` for every head. See the module doc.
pub fn attention(
    pb: &mut PlanBuilder,
    q: TensorId,
    k: TensorId,
    v: TensorId,
    opt: &Attention,
) -> Result<TensorId> {
    Ok(record(pb, Query::Stored(q), [k, v], opt, false)?.0)
}

/// [`attention`], also writing the statistics of its output rows per head, [Nq, heads, 2]
/// f32 of (mean, M2) over each head's 64 columns as stored: the partials a GEMM reading
/// the output normalises its rows from ([`crate::ops::matmul::RowNorm::partials`]).
/// Refused where [`stats_fit`] is false.
pub fn attention_with_stats(
    pb: &mut PlanBuilder,
    q: TensorId,
    k: TensorId,
    v: TensorId,
    opt: &Attention,
) -> Result<(TensorId, TensorId)> {
    let (o, stats) = record(pb, Query::Stored(q), [k, v], opt, true)?;
    Ok((o, stats.expect("record writes statistics when asked")))
}

/// What the kernel takes its queries from.
#[derive(Clone, Copy)]
enum Query<'a> {
    /// A tensor of queries.
    Stored(TensorId),
    /// The input of the queries' Linear layer, which the split kernel runs.
    Projected(TensorId, &'a QueryProj),
}

/// [`attention`], with the statistics where `stats`.
fn record(
    pb: &mut PlanBuilder,
    query: Query<'_>,
    [k, v]: [TensorId; 2],
    opt: &Attention,
    stats: bool,
) -> Result<(TensorId, Option<TensorId>)> {
    let (q, sq, proj) = match query {
        Query::Stored(q) => (q, pb.shape(q).to_vec(), None),
        Query::Projected(x, p) => (x, p.check(pb, x)?, Some(p)),
    };
    let (sk, sv) = (pb.shape(k).to_vec(), pb.shape(v).to_vec());
    let h = opt.heads;
    let bad = |d: String| {
        shape_err(
            "attention",
            format!("q {sq:?}, k {sk:?}, v {sv:?}, {h} heads: {d}"),
        )
    };
    if sq.len() != 2 || sk.len() != 2 || sv != sk || sq[1] != sk[1] || h == 0 || sq[1] % h != 0 {
        return Err(bad(
            "need q [Nq, heads*head_dim] and k, v [Nk, heads*head_dim]".into(),
        ));
    }
    let head_dim = sq[1] / h;
    if head_dim > MAX_HEAD_DIM || !head_dim.is_multiple_of(4) || sk[0] == 0 || sq[0] == 0 {
        return Err(bad(format!(
            "head_dim {head_dim} must be a multiple of 4 up to {MAX_HEAD_DIM}, and Nq, Nk nonzero"
        )));
    }
    let (tq, tkv) = (pb.dtype(q), pb.dtype(k));
    if pb.dtype(v) != tkv {
        return Err(bad("k and v must share a dtype".into()));
    }
    if let Some(m) = opt.mask {
        if pb.shape(m) != [sq[0], sk[0]] {
            return Err(bad(format!(
                "mask {:?} must be [{}, {}]",
                pb.shape(m),
                sq[0],
                sk[0]
            )));
        }
    }
    let kernel = pick(pb, opt.kernel, (sq[0], sk[0]), head_dim).map_err(bad)?;
    if proj.is_some() && kernel != Kernel::Split {
        return Err(bad(format!(
            "queries projected in the kernel need the split kernel, got {kernel:?}"
        )));
    }
    if stats && !stats_fit(pb, kernel, (sq[0], sk[0]), head_dim) {
        return Err(bad(format!(
            "statistics need head_dim {STATS_HEAD_DIM} and a kernel other than split, \
             got {head_dim} and {kernel:?}"
        )));
    }
    let query = match proj {
        Some(_) => format!("proj({})", pb.short(q)),
        None => pb.short(q),
    };
    let label = format!("attention({query}, {}, {})", pb.short(k), pb.short(v));
    let o = pb.temp(&label, &sq, tq);
    let types = Types {
        q: tq,
        kv: tkv,
        mask: opt.mask.map_or(DType::F16, |m| pb.dtype(m)),
    };
    let defines = proj.map(|p| p.defines(pb));
    let src = source(kernel, head_dim, opt.mask.is_some(), types, stats, defines);
    let mut params = vec![sq[0] as u32, sk[0] as u32, h as u32, opt.scale.to_bits()];
    params.extend(proj.map_or([0; 2], |p| p.params(pb, q)));
    let mut binds = vec![
        Bind::Params(params),
        Bind::Read(q),
        Bind::Read(k),
        Bind::Read(v),
        opt.mask.map_or(Bind::Unused, Bind::Read),
        Bind::Write(o),
    ];
    let partials = stats.then(|| {
        let t = pb.temp(&format!("{label}.stats"), &[sq[0], h, 2], DType::F32);
        binds.push(Bind::Write(t));
        t
    });
    if let Some(p) = proj {
        binds.push(Bind::Unused); // no statistics: the split kernel
        binds.extend(p.binds());
    }
    let groups = match kernel {
        Kernel::Split => [sq[0] as u32, h as u32, 1],
        Kernel::Coop(c) => [sq[0].div_ceil(c.size as usize) as u32, h as u32, 1],
        // Rows and Tiled: 64 queries a workgroup.
        _ => [sq[0].div_ceil(64) as u32, h as u32, 1],
    };
    pb.dispatch(&label, src, binds, groups)?;
    // q . k and p . v over every head, hidden keys included; and the queries' Linear.
    let proj_flops = proj.map_or(0, |_| 2 * sq[0] * sq[1] * pb.shape(q)[1]);
    pb.count_flops(4 * sq[0] * sk[0] * sq[1] + proj_flops);
    Ok((o, partials))
}

/// CPU reference of [`attention`]: scores, mask (with the fully-masked-row rule),
/// softmax and weighted sum, one query at a time.
pub fn attention_ref(
    q: &HostTensor,
    k: &HostTensor,
    v: &HostTensor,
    heads: usize,
    scale: f32,
    mask: Option<&HostTensor>,
) -> HostTensor {
    let (nq, nk, width) = (q.shape[0], k.shape[0], q.shape[1]);
    let hd = width / heads;
    let mut o = vec![0f32; nq * width];
    for_each_row(&mut o, width, |i, out| {
        let hidden = |j: usize| mask.is_some_and(|m| m.data[i * nk + j] > 0.5);
        let row_masked = (0..nk).any(|j| !hidden(j));
        let mut scores = vec![0f32; nk];
        for h in 0..heads {
            let qi = &q.data[i * width + h * hd..][..hd];
            for (j, s) in scores.iter_mut().enumerate() {
                let kj = &k.data[j * width + h * hd..][..hd];
                *s = if row_masked && hidden(j) {
                    f32::NEG_INFINITY
                } else {
                    dot(qi, kj) * scale
                };
            }
            let m = scores.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = scores.iter().map(|s| (s - m).exp()).collect();
            let sum: f32 = e.iter().sum();
            let acc = &mut out[h * hd..][..hd];
            for (j, &ej) in e.iter().enumerate() {
                for (a, &vv) in acc.iter_mut().zip(&v.data[j * width + h * hd..][..hd]) {
                    *a += ej * vv;
                }
            }
            acc.iter_mut().for_each(|a| *a /= sum);
        }
    });
    HostTensor::new(&q.shape, o)
}

#[cfg(test)]
#[path = "attention_tests.rs"]
mod tests;

#[cfg(test)]
#[path = "attention_stats_tests.rs"]
mod stats_tests;
