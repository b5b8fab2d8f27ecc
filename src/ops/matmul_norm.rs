//! [`super::matmul`]'s row norms: a LayerNorm of A's rows in the prologue ([`RowNorm`]),
//! from A itself or from the partial statistics the GEMM that wrote A left
//! ([`super::matmul_with_stats`]), and of the output's rows after the epilogue
//! ([`OutNorm`]); when each fits and pays.

use super::gemm::{self, Variant};
use super::Prologue;
use crate::error::{shape_err, Result};
use crate::gpu::{PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{numel, DType};

/// [`OutNorm`]'s kernel for few rows, after the parts above and `reduce.wgsl`.
const ROWS_NORM: &str = include_str!("../../shaders/matmul_rows_norm.wgsl");
/// [`OutNorm`]'s kernel on the tiled cores, after the parts above.
const TILES_NORM: &str = include_str!("../../shaders/matmul_tiles_norm.wgsl");

/// Columns of an output row one partial of [`super::matmul_with_stats`] covers (a tile's).
pub const STATS_COLS: usize = 64;

/// A LayerNorm over each row of A (its K elements) in the GEMM's prologue
/// (`shaders/matmul_norm.wgsl`, weights at bindings 11 and 12), so that the norm's
/// output never goes to memory: `layer_norm(A)`, or with `gate` (A's shape)
/// `layer_norm(silu(A) * gate)`, as [`crate::ops::layer_norm::layer_norm_ref`] and
/// [`crate::ops::layer_norm::swiglu_layer_norm`] compute them. `gamma`, `beta`: \[K], one
/// dtype. Without `partials`, every workgroup computes its own rows' statistics
/// (`matmul_norm_rows.wgsl`): the rows are read twice more per 64 (or 16) output columns,
/// against the norm's one write and one read of them. With `partials` (no `gate`), they
/// come from the partial statistics the GEMM that wrote A left
/// ([`super::matmul_with_stats`], `matmul_norm_partials.wgsl`): A's rows are read once,
/// as the GEMM reads them.
#[derive(Clone, Copy, Debug)]
pub struct RowNorm {
    pub gamma: TensorId,
    pub beta: TensorId,
    pub eps: f32,
    pub gate: Option<TensorId>,
    pub partials: Option<TensorId>,
}

/// Whether a matmul can LayerNorm A in its prologue here: every core can, given the
/// storage buffers its bindings 1 to 12 take at most (fewer where slots go unused, as
/// 9 and 10, RoPE's, where it does not rotate).
pub fn norm_fits(ctx: &crate::gpu::GpuContext) -> bool {
    ctx.limits.max_storage_buffers_per_shader_stage >= 12
}

/// Whether a row norm in the prologue of a GEMM with `m` rows saves more than it costs:
/// every workgroup recomputes its rows' statistics, two more reads of its A rows for
/// each 64 (tiled, coop) or 16 (plain) output columns, where the norm's own dispatch
/// reads them three times and writes them once. That pays for few rows, where the rows
/// are a few kilobytes and the dispatch saved is what costs: up to
/// [`gemm::SKINNY_ROWS`]. At EVA02's 1025 rows it does not: on Mesa 22.3's lavapipe the
/// fused norm2 -> w1, w2 (768 to 2 x 2048) took 4885 ms against 3900 ms for the norm
/// then the GEMM, and the gated ffn_ln -> w3 2793 against 2013 (`cargo bench --bench
/// kernels -- normed`, `-- gated`); on a GPU the re-reads of w1, w2's 3 MB of rows come
/// to some 200 MB of cache traffic against one dispatch saved. (A norm from partials
/// reads no row twice and pays at any count.)
pub fn norm_pays(m: usize) -> bool {
    m <= gemm::SKINNY_ROWS
}

/// A LayerNorm of each output row (its N elements) after [`super::matmul`]'s epilogue, a
/// post-norm block's residual branch and its norm as one dispatch (weights at bindings
/// 11 and 12). Two kernels, by the matmul's variant: on the tiled cores, a workgroup
/// computes 64 whole rows block by block and normalises them as stored
/// (`shaders/matmul_tiles_norm.wgsl`), for any N; on the others, a workgroup computes 8
/// whole rows with every column in workgroup memory (`shaders/matmul_rows_norm.wgsl`),
/// for few rows of at most [`OUT_NORM_MAX_N`] columns. `gamma`, `beta`: \[N], one dtype.
#[derive(Clone, Copy, Debug)]
pub struct OutNorm {
    pub gamma: TensorId,
    pub beta: TensorId,
    pub eps: f32,
}

/// Which kernel runs an [`OutNorm`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum OutNormKernel {
    /// `matmul_rows_norm.wgsl`: 8 rows a workgroup, read singly as the plain core.
    Rows,
    /// `matmul_tiles_norm.wgsl` on the tiled core (plain or broadcast) that was asked for.
    Tiles,
}

impl OutNormKernel {
    /// The tiles kernel where `v` is a tiled core; else the rows kernel (the plain core's
    /// few rows, and the cooperative core, which has no whole-row form).
    pub(super) fn for_variant(v: Variant) -> Self {
        match v {
            Variant::Tiled | Variant::TiledBroadcast => OutNormKernel::Tiles,
            Variant::Plain | Variant::Coop(_) => OutNormKernel::Rows,
        }
    }
}

/// The widest row the rows kernel of [`OutNorm`] stages in workgroup memory (`RN_COLS`).
pub const OUT_NORM_MAX_N: usize = 512;
/// Rows a workgroup of [`OutNorm`]'s rows kernel computes (`RN_ROWS`).
pub(super) const OUT_NORM_ROWS: usize = 8;
/// Rows a workgroup of [`OutNorm`]'s tiles kernel computes (the tiled core's `TILE_M`).
pub(super) const TILES_NORM_ROWS: usize = 64;

/// Whether [`super::matmul`] on core `v` can LayerNorm its `m` x `n` output in the
/// epilogue here and should, with 12 storage buffers. On a tiled core, where the adapter
/// [`runs_workgroups_serially`](crate::gpu::GpuContext::runs_workgroups_serially): the
/// tiles kernel reads B once per 64 rows, as the tiled GEMM does, and the norm reads the
/// rows it just wrote, but it has a quarter of the GEMM's workgroups at N = 256. On the
/// others, rows of at most `n` <= [`OUT_NORM_MAX_N`] columns, at most
/// [`gemm::SKINNY_ROWS`] of them (the rows kernel reads B once per 8 rows).
pub fn out_norm_fits(ctx: &crate::gpu::GpuContext, v: Variant, m: usize, n: usize) -> bool {
    let kernel_fits = match OutNormKernel::for_variant(v) {
        OutNormKernel::Tiles => ctx.runs_workgroups_serially(),
        OutNormKernel::Rows => n <= OUT_NORM_MAX_N && m <= gemm::SKINNY_ROWS,
    };
    norm_fits(ctx) && kernel_fits
}

/// Whether [`super::matmul_with_stats`] can run on core `v` here, where [`partials_fit`]:
/// on the tiled cores, whose invocations hold their outputs to the end, and on the
/// cooperative core where it can keep its 64x64 block as stored (16 KiB) beside its
/// tiles, in 32 KiB of workgroup memory.
pub fn stats_fit(ctx: &crate::gpu::GpuContext, v: Variant) -> bool {
    let fits = match v {
        Variant::Tiled | Variant::TiledBroadcast => true,
        Variant::Coop(_) => ctx.limits.max_compute_workgroup_storage_size >= 32 * 1024,
        Variant::Plain => false,
    };
    fits && partials_fit(ctx)
}

/// Whether a matmul can write or read row partials here: 14 storage buffers (bindings 13
/// and 14 carry them out and in).
pub fn partials_fit(ctx: &crate::gpu::GpuContext) -> bool {
    ctx.limits.max_storage_buffers_per_shader_stage >= 14
}

/// [`OutNorm`]'s rows kernel on the operands `source` describes (on the plain core),
/// with its weights of `tw`.
pub(super) fn rows_norm_source(src: ShaderSource, tw: DType) -> ShaderSource {
    let mut src = src
        .part(crate::ops::reduce_shader())
        .part(ROWS_NORM)
        .alias("TW", tw.wgsl());
    src.entry = "matmul_rows_norm";
    src
}

/// [`OutNorm`]'s tiles kernel on the operands `source` describes (on a tiled core), with
/// its weights of `tw`.
pub(super) fn tiles_norm_source(src: ShaderSource, tw: DType) -> ShaderSource {
    let mut src = src.part(TILES_NORM).alias("TW", tw.wgsl());
    src.entry = "matmul_tiles_norm";
    src
}

/// Whether a norm's `gamma` and `beta` are both [`len`] and of one dtype.
pub(super) fn norm_weights_fit(
    pb: &PlanBuilder,
    (gamma, beta): (TensorId, TensorId),
    len: usize,
) -> bool {
    pb.shape(gamma) == [len] && pb.shape(beta) == [len] && pb.dtype(gamma) == pb.dtype(beta)
}

/// Checks an [`OutNorm`] of an output of `n` columns read through `prologue`, run by
/// `kernel`; returns its `ln_eps` param (as bits).
pub(super) fn check_out_norm(
    pb: &PlanBuilder,
    o: &OutNorm,
    n: usize,
    prologue: &Prologue,
    kernel: OutNormKernel,
) -> Result<usize> {
    let (sg, sb) = (pb.shape(o.gamma), pb.shape(o.beta));
    let why = if matches!(prologue, Prologue::Norm(_)) {
        "a row norm of A and of the output together".to_string()
    } else if kernel == OutNormKernel::Rows && n > OUT_NORM_MAX_N {
        format!("an output norm over {n} columns off the tiled cores (at most {OUT_NORM_MAX_N})")
    } else if !norm_weights_fit(pb, (o.gamma, o.beta), n) {
        format!("output norm weights {sg:?} and {sb:?} (both [{n}], one dtype)")
    } else {
        return Ok(o.eps.to_bits() as usize);
    };
    Err(shape_err("matmul", format!("cannot run {why}")))
}

/// Checks a [`RowNorm`]'s weights and partials against `a` of shape `sa` (its gate is
/// the caller's to check).
pub(super) fn check_row_norm(
    pb: &PlanBuilder,
    op: &'static str,
    sa: &[usize],
    n: &RowNorm,
) -> Result<()> {
    let k = sa[sa.len() - 1];
    let (sg, sb) = (pb.shape(n.gamma), pb.shape(n.beta));
    if !norm_weights_fit(pb, (n.gamma, n.beta), k) {
        return Err(shape_err(
            op,
            format!("norm weights {sg:?} and {sb:?} must both be [{k}], one dtype"),
        ));
    }
    if let Some(t) = n.partials {
        // One row of partials per row of A, of STATS_COLS-column tiles.
        let want = [numel(&sa[..sa.len() - 1]), k.div_ceil(STATS_COLS), 2];
        if n.gate.is_some() || pb.shape(t) != want || pb.dtype(t) != DType::F32 {
            return Err(shape_err(
                op,
                format!(
                    "norm partials {:?} {:?} must be {want:?} f32, with no gate",
                    pb.shape(t),
                    pb.dtype(t)
                ),
            ));
        }
    }
    Ok(())
}
