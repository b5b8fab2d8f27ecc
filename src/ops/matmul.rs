//! Matmul: `C = act(A' @ B + bias) + R`, f16 (or f32) in and out, f32 accumulation.
//! A' is A as the GEMM reads it ([`Prologue`]): as it is, plus a tensor of its shape,
//! or each row LayerNorm-ed (of SwiGLU's product with a gate of its shape).
//!
//! - `a`: [..., M, K]; the leading dims are the batch.
//! - `b`: [K, N] shared by every batch, or [batch, K, N]; with `trans_b`, [N, K] or
//!   [batch, N, K] (PyTorch's Linear weight layout).
//! - `bias`: \[N]. `residual`: the output's shape. Output: [..., M, N].

use super::activation::Activation;
use super::gemm::{self, Epilogue, Variant};
use super::rows::{dot, for_each_row};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, TensorId};
use crate::tensor::{numel, DType, HostTensor};

#[path = "matmul_norm.rs"]
mod norm;
use norm::{
    check_out_norm, check_row_norm, rows_norm_source, tiles_norm_source, OutNormKernel,
    OUT_NORM_ROWS, TILES_NORM_ROWS,
};
pub use norm::{
    norm_fits, norm_pays, out_norm_fits, partials_fit, stats_fit, OutNorm, RowNorm, OUT_NORM_MAX_N,
    STATS_COLS,
};

#[path = "matmul_shader.rs"]
mod shader;
pub use shader::shader_variants;
use shader::{source, ReadsA};

/// [`Prologue::AddFrom`]'s column is a multiple of this: the widest block of columns a
/// GEMM core computes (the tiled and cooperative cores' 64; the plain core's are 16).
pub const ADD_FROM_STEP: usize = 64;

/// What the GEMM does to A as it reads it, in f32.
#[derive(Clone, Copy, Debug, Default)]
pub enum Prologue {
    /// A as it is.
    #[default]
    None,
    /// `A + t`, `t` of A's shape (a position embedding), for the batches (a stacked
    /// Linear's planes) below `n`; the others read A.
    Add(TensorId, usize),
    /// `A + t` for the output columns from `n` on (Linears concatenated along N, the
    /// later ones reading it), A for those before: `n` a multiple of [`ADD_FROM_STEP`],
    /// so that every core's blocks of columns lie on one side. Not with an [`OutNorm`].
    AddFrom(TensorId, usize),
    /// Each row of A LayerNorm-ed ([`RowNorm`]).
    Norm(RowNorm),
}

/// Options of [`matmul`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Matmul {
    /// `b` is stored [N, K].
    pub trans_b: bool,
    pub epilogue: Epilogue,
    /// Output dtype; `None` keeps `a`'s.
    pub out: Option<DType>,
    pub variant: Variant,
    /// What the core does to `a` as it reads it.
    pub prologue: Prologue,
    /// A LayerNorm of each output row after the epilogue ([`OutNorm`]), not with a
    /// [`Prologue::Norm`]: on the tiled core `variant` names, else on the rows kernel.
    pub out_norm: Option<OutNorm>,
}

/// EVA02's rotary embedding in [`linear_planes`]' epilogue (`shaders/matmul_rope.wgsl`,
/// with its two tables as bindings 9 and 10; other matmuls declare neither), as
/// [`super::rope::rope`] applies it: planes `0..planes` rotate their rows
/// `start..start + count`, `cos` and `sin` [count, head_dim] f32.
#[derive(Clone, Copy, Debug)]
pub struct PlaneRope {
    pub cos: TensorId,
    pub sin: TensorId,
    pub planes: usize,
    pub start: usize,
    pub heads: usize,
}

/// Whether [`linear_planes`] can rotate in its epilogue on core `v`: it needs each
/// column's partner, which the tiled and cooperative cores hold and the plain one does
/// not, and two more storage buffers than the GEMM's eight.
pub fn rope_fits(ctx: &crate::gpu::GpuContext, v: Variant) -> bool {
    v != Variant::Plain && ctx.limits.max_storage_buffers_per_shader_stage >= 10
}

/// Bindings 6 on, after the epilogue's: the tensor added to A or SwiGLU's gate, A and B
/// four at a time, RoPE's tables, the row norm's weights, the output rows' partial
/// statistics (`stats`) and the norm's partials (as far as any is used).
fn more_binds(
    prologue: &Prologue,
    (a, b): (TensorId, TensorId),
    vec4: (bool, bool),
    rope: Option<&PlaneRope>,
    out_norm: Option<&OutNorm>,
    stats: Option<TensorId>,
) -> Vec<Bind> {
    let (a2, partials) = match *prologue {
        Prologue::Add(t, _) | Prologue::AddFrom(t, _) => (Some(t), None),
        Prologue::Norm(n) => (n.gate, n.partials),
        Prologue::None => (None, None),
    };
    let mut binds = vec![
        a2.map_or(Bind::Unused, Bind::Read),
        gemm::vec4_bind(a, vec4.0),
        gemm::vec4_bind(b, vec4.1),
    ];
    // Binding `i` is `bind`, after `Unused` for any slots before it that go unused.
    let mut put = |i: usize, bind: Bind| {
        while binds.len() < i - 6 {
            binds.push(Bind::Unused);
        }
        binds.push(bind);
    };
    if let Some(r) = rope {
        put(9, Bind::Read(r.cos));
        put(10, Bind::Read(r.sin));
    }
    // Bindings 11 and 12: the row norm's weights, of A's rows or of the output's.
    let norm = match (prologue, out_norm) {
        (Prologue::Norm(n), _) => Some((n.gamma, n.beta)),
        (_, Some(o)) => Some((o.gamma, o.beta)),
        _ => None,
    };
    if let Some((gamma, beta)) = norm {
        put(11, Bind::Read(gamma));
        put(12, Bind::Read(beta));
    }
    if let Some(t) = stats {
        put(13, Bind::Write(t));
    }
    if let Some(t) = partials {
        put(14, Bind::Read(t));
    }
    binds
}

/// Whether [`matmul`]'s core reads `a` and `b` four at a time: A is contiguous along K,
/// B along K with `trans_b`, else along N.
fn reads_vec4(
    pb: &PlanBuilder,
    v: Variant,
    (a, b): (TensorId, TensorId),
    (n, k): (usize, usize),
    trans_b: bool,
) -> (bool, bool) {
    let b_len = if trans_b { k } else { n };
    (
        gemm::reads_vec4(pb, v, a, k),
        gemm::reads_vec4(pb, v, b, b_len),
    )
}

/// Dimensions of a matmul: (batch, M, N, K, whether `b` is batched).
fn dims(
    sa: &[usize],
    sb: &[usize],
    trans_b: bool,
) -> std::result::Result<(usize, usize, usize, usize, bool), String> {
    if sa.len() < 2 || !(2..=3).contains(&sb.len()) {
        return Err(format!("a {sa:?} needs rank >= 2 and b {sb:?} rank 2 or 3"));
    }
    let (m, k) = (sa[sa.len() - 2], sa[sa.len() - 1]);
    let batch = numel(&sa[..sa.len() - 2]);
    let (kb, n) = match trans_b {
        false => (sb[sb.len() - 2], sb[sb.len() - 1]),
        true => (sb[sb.len() - 1], sb[sb.len() - 2]),
    };
    if kb != k {
        let layout = if trans_b { "[N, K]" } else { "[K, N]" };
        return Err(format!(
            "a {sa:?} has K = {k}, but b {sb:?} (as {layout}) has K = {kb}"
        ));
    }
    let batched = sb.len() == 3;
    if batched && sb[0] != batch {
        return Err(format!(
            "a {sa:?} has batch {batch}, but b {sb:?} has batch {}",
            sb[0]
        ));
    }
    Ok((batch, m, n, k, batched))
}

/// Records `act(a @ b + bias) + residual`. See the module doc for shapes.
pub fn matmul(pb: &mut PlanBuilder, a: TensorId, b: TensorId, opt: &Matmul) -> Result<TensorId> {
    record(pb, a, b, opt, false).map(|(c, _)| c)
}

/// [`matmul`], also writing the partial LayerNorm statistics of every output row: for each
/// [`STATS_COLS`]-column tile, the (mean, M2) of the stored values, [rows, tiles, 2] f32
/// with `rows` the output's rows (batch included). A [`RowNorm`] with these `partials`
/// normalises the output's rows as a later GEMM reads them, with no pass over them first.
/// Runs where [`stats_fit`], without an [`OutNorm`].
pub fn matmul_with_stats(
    pb: &mut PlanBuilder,
    a: TensorId,
    b: TensorId,
    opt: &Matmul,
) -> Result<(TensorId, TensorId)> {
    let (c, stats) = record(pb, a, b, opt, true)?;
    Ok((c, stats.expect("asked for")))
}

/// [`matmul`], with the output rows' partial statistics where `stats`.
fn record(
    pb: &mut PlanBuilder,
    a: TensorId,
    b: TensorId,
    opt: &Matmul,
    stats: bool,
) -> Result<(TensorId, Option<TensorId>)> {
    let (sa, sb) = (pb.shape(a).to_vec(), pb.shape(b).to_vec());
    let (batch, m, n, k, batched) =
        dims(&sa, &sb, opt.trans_b).map_err(|e| shape_err("matmul", e))?;
    let mut out_shape = sa.clone();
    *out_shape.last_mut().unwrap() = n; // rank >= 2 was checked above
    let ep = &opt.epilogue;
    let ty = opt.out.unwrap_or(pb.dtype(a));
    ep.check(pb, "matmul", n, pb.dtype(b), &out_shape, ty)?;
    let (add_below, mut eps, add_from) = check_prologue(pb, "matmul", a, &opt.prologue, batch)?;
    // The output norm with the kernel that runs it.
    let out_norm = opt
        .out_norm
        .map(|o| (o, OutNormKernel::for_variant(opt.variant)));
    if let Some((o, kernel)) = &out_norm {
        // The rows kernel has no blocks of columns for an add from a column on.
        if matches!(opt.prologue, Prologue::AddFrom(..)) {
            return Err(shape_err(
                "matmul",
                "an output norm after A + t from a column on",
            ));
        }
        eps = check_out_norm(pb, o, n, &opt.prologue, *kernel)?;
    }
    if stats && (opt.out_norm.is_some() || !stats_fit(pb.ctx(), opt.variant)) {
        return Err(shape_err(
            "matmul",
            format!(
                "row statistics need a tiled or cooperative core (with 32 KiB of workgroup \
                 memory) and no output norm (got {:?})",
                opt.variant
            ),
        ));
    }
    let label = format!("matmul({}, {})", pb.short(a), pb.short(b));
    let c = pb.temp(&label, &out_shape, ty);
    let stats = stats.then(|| {
        let tiles = n.div_ceil(STATS_COLS);
        pb.temp(
            &format!("stats({label})"),
            &[batch * m, tiles, 2],
            DType::F32,
        )
    });
    // The output norm's rows kernel reads singly, as the plain core.
    let variant = match out_norm {
        Some((_, OutNormKernel::Rows)) => Variant::Plain,
        _ => opt.variant,
    };
    let vec4 = reads_vec4(pb, variant, (a, b), (n, k), opt.trans_b);
    let mut src = ep.define(source(
        variant,
        opt.trans_b,
        ReadsA::of(pb, &opt.prologue),
        (pb.dtype(a), pb.dtype(b), ty),
        vec4,
        false,
        stats.is_some(),
    ));
    let mut groups = variant.groups(m, n, batch);
    if let Some((o, kernel)) = out_norm {
        // The tiles kernel's row blocks go along x (matmul_tiles_norm.wgsl says why).
        let tw = pb.dtype(o.gamma);
        (src, groups) = match kernel {
            OutNormKernel::Rows => (
                rows_norm_source(src, tw),
                [1, m.div_ceil(OUT_NORM_ROWS) as u32, batch as u32],
            ),
            OutNormKernel::Tiles => (
                tiles_norm_source(src, tw),
                [m.div_ceil(TILES_NORM_ROWS) as u32, 1, batch as u32],
            ),
        };
    }
    let b_bs = if batched { k * n } else { 0 };
    let params = [
        m,
        n,
        k,
        m * k,
        b_bs,
        m * n,
        0,
        add_below,
        0,
        0,
        0,
        0,
        eps,
        add_from,
    ];
    let mut binds = ep.binds(&params, a, b, c);
    binds.extend(more_binds(
        &opt.prologue,
        (a, b),
        vec4,
        None,
        opt.out_norm.as_ref(),
        stats,
    ));
    pb.dispatch(&label, src, binds, groups)?;
    pb.count_flops(2 * batch * m * n * k);
    Ok((c, stats))
}

/// `a' @ w[p]^T + bias[p]` for every plane p of `w` [P, N, K] (Linear layout, as one
/// weight file's P layers of one input stacked), in one dispatch: P outputs [M, N] of
/// dtype `out`. They are views of one [P * Mp, N] tensor, Mp >= M the least row count
/// at which every plane starts at an offset the adapter binds; `bias` is [P, N].
/// `prologue`: how `a` is read (`a'`); [`Prologue::Add`]'s `n` counts planes. `rope`:
/// rotated as [`PlaneRope`] says, where [`rope_fits`] (an error elsewhere), and not with
/// an added input.
#[allow(clippy::too_many_arguments)]
pub fn linear_planes(
    pb: &mut PlanBuilder,
    a: TensorId,
    prologue: Prologue,
    w: TensorId,
    bias: Option<TensorId>,
    out: DType,
    variant: Variant,
    rope: Option<PlaneRope>,
) -> Result<Vec<TensorId>> {
    let (sa, sw) = (pb.shape(a).to_vec(), pb.shape(w).to_vec());
    let bad = |d: &str| shape_err("linear_planes", format!("a {sa:?}, w {sw:?}: {d}"));
    if sa.len() != 2 || sw.len() != 3 || sw[2] != sa[1] || sw[0] == 0 {
        return Err(bad("need a [M, K] and w [P, N, K]"));
    }
    let (m, k, planes, n) = (sa[0], sa[1], sw[0], sw[1]);
    if let Some(b) = bias {
        if pb.shape(b) != [planes, n] || pb.dtype(b) != pb.dtype(w) {
            return Err(bad(&format!(
                "bias {:?} {:?} must be [{planes}, {n}] {:?}",
                pb.shape(b),
                pb.dtype(b),
                pb.dtype(w)
            )));
        }
    }
    let (added, eps, add_from) = check_prologue(pb, "linear_planes", a, &prologue, planes)?;
    let adds = matches!(prologue, Prologue::Add(..) | Prologue::AddFrom(..));
    let rope_params = match rope {
        Some(r) => check_rope(pb, r, (m, n, planes), variant, adds).map_err(|e| bad(&e))?,
        None => [0; 4],
    };
    let mp = pb.bindable_rows(m, n * out.size());
    let label = format!("matmul({}, {})", pb.short(a), pb.short(w));
    let c = pb.temp(&label, &[planes * mp, n], out);
    let ep = Epilogue {
        bias,
        ..Default::default()
    };
    let vec4 = reads_vec4(pb, variant, (a, w), (n, k), true);
    let types = (pb.dtype(a), pb.dtype(w), out);
    let reads = ReadsA::of(pb, &prologue);
    let src = ep.define(source(
        variant,
        true,
        reads,
        types,
        vec4,
        rope.is_some(),
        false,
    ));
    // A shared by every plane (batch stride 0); w, bias and C one plane per batch.
    let mut params = vec![m, n, k, 0, n * k, mp * n, n, added];
    params.extend(rope_params);
    params.extend([eps, add_from]);
    let mut binds = ep.binds(&params, a, w, c);
    binds.extend(more_binds(
        &prologue,
        (a, w),
        vec4,
        rope.as_ref(),
        None,
        None,
    ));
    pb.dispatch(&label, src, binds, variant.groups(m, n, planes))?;
    pb.count_flops(2 * planes * m * n * k);
    (0..planes)
        .map(|p| super::layout::slice_rows(pb, c, p * mp, m))
        .collect()
}

/// The params `rope` gives a [`linear_planes`] of (M, N, planes) on `v` (rope_below,
/// rope_start, rope_count, head_dim), or why it cannot run there.
fn check_rope(
    pb: &PlanBuilder,
    r: PlaneRope,
    (m, n, planes): (usize, usize, usize),
    v: Variant,
    added: bool,
) -> std::result::Result<[usize; 4], String> {
    if !rope_fits(pb.ctx(), v) || added {
        return Err(format!("RoPE in the epilogue needs a tiled or coop core with 10 storage buffers and no added input (got {v:?})"));
    }
    let ts = pb.shape(r.cos).to_vec();
    let head_dim = n / r.heads.max(1);
    let ok = r.heads > 0
        && n.is_multiple_of(r.heads)
        && head_dim.is_multiple_of(2)
        && ts.len() == 2
        && ts[1] == head_dim
        && pb.shape(r.sin) == ts
        && pb.dtype(r.cos) == DType::F32
        && pb.dtype(r.sin) == DType::F32
        && r.start + ts[0] <= m
        && r.planes <= planes;
    if !ok {
        return Err(format!(
            "RoPE tables {ts:?} ({} heads, rows {}.., {} planes) do not fit [{m}, {n}] x {planes}",
            r.heads, r.start, r.planes
        ));
    }
    Ok([r.planes, r.start, ts[0], head_dim])
}

/// Checks `p` against `a` [..., M, K] read in `batch` batches: a tensor added or a gate
/// of `a`'s shape, norm weights [K] of one dtype. Returns the params `add_below` (the
/// batches that read the added tensor), `ln_eps` (as its bits) and `add_from` (the first
/// column that reads it).
fn check_prologue(
    pb: &PlanBuilder,
    op: &'static str,
    a: TensorId,
    p: &Prologue,
    batch: usize,
) -> Result<(usize, usize, usize)> {
    let sa = pb.shape(a).to_vec();
    let like_a = |what: &str, t: TensorId| match pb.shape(t) == sa.as_slice() {
        true => Ok(()),
        false => Err(shape_err(
            op,
            format!("{what} {:?} must be a's {sa:?}", pb.shape(t)),
        )),
    };
    match *p {
        Prologue::None => Ok((0, 0, 0)),
        Prologue::Add(t, n) => like_a("added", t).map(|()| (n.min(batch), 0, 0)),
        Prologue::AddFrom(t, from) => {
            like_a("added", t)?;
            if !from.is_multiple_of(ADD_FROM_STEP) {
                return Err(shape_err(
                    op,
                    format!("A + t from column {from}: not a multiple of {ADD_FROM_STEP}"),
                ));
            }
            Ok((batch, 0, from))
        }
        Prologue::Norm(n) => {
            if let Some(g) = n.gate {
                like_a("gate", g)?;
            }
            check_row_norm(pb, op, &sa, &n)?;
            Ok((0, n.eps.to_bits() as usize, 0))
        }
    }
}

/// CPU reference of [`matmul`], plain loops in f32 (rows shared out over the cores).
pub fn matmul_ref(
    a: &HostTensor,
    b: &HostTensor,
    trans_b: bool,
    bias: Option<&HostTensor>,
    act: Activation,
    residual: Option<&HostTensor>,
) -> HostTensor {
    let (batch, m, n, k, batched) =
        dims(&a.shape, &b.shape, trans_b).expect("matmul_ref: bad shapes");
    let mut out_shape = a.shape.clone();
    *out_shape.last_mut().unwrap() = n;
    let mut c = vec![0f32; batch * m * n];
    for_each_row(&mut c, n, |r, row| {
        let (bt, i) = (r / m, r % m);
        let ar = &a.data[(bt * m + i) * k..][..k];
        let bb = &b.data[if batched { bt * k * n } else { 0 }..][..k * n];
        if trans_b {
            // b is [N, K]: each output is the dot product of two rows.
            for (j, out) in row.iter_mut().enumerate() {
                *out = dot(ar, &bb[j * k..][..k]);
            }
        } else {
            for (kk, &av) in ar.iter().enumerate() {
                for (out, &bv) in row.iter_mut().zip(&bb[kk * n..][..n]) {
                    *out += av * bv;
                }
            }
        }
        for (j, out) in row.iter_mut().enumerate() {
            let res = residual.map(|t| t.data[r * n + j]);
            *out = Epilogue::apply(act, *out, bias.map(|b| b.data[j]), res);
        }
    });
    HostTensor::new(&out_shape, c)
}

#[cfg(test)]
#[path = "matmul_tests.rs"]
mod tests;

#[cfg(test)]
#[path = "matmul_norm_tests.rs"]
mod norm_tests;

#[cfg(test)]
#[path = "matmul_stats_tests.rs"]
mod stats_tests;
