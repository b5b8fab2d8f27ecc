//! Multi-scale deformable attention (Deformable DETR's MSDeformAttn core, as mmcv's
//! `multi_scale_deformable_attn_pytorch` computes it): every query samples `points`
//! locations on each level around its reference point and sums them with softmax weights.
//!
//! - `value`: [sum_l H_l W_l, heads * head_dim], the levels' tokens one after another,
//!   row-major within a level (the `value_proj` output).
//! - `offsets`: [Nq, heads * levels * points * 2], (x, y) in pixels of the level
//!   (`sampling_offsets` output, viewed as [heads, levels, points, 2]).
//! - `logits`: [Nq, heads * levels * points] (`attention_weights` output); the softmax
//!   runs jointly over levels x points, per head.
//! - Or all three as one `packed` [Nq, heads * head_dim + heads * levels * points * 3],
//!   each row its value, then its offsets, then its logits ([`deform_attn_packed`]: the
//!   three Linear layers of the pixel decoder's self-attention, whose queries are the
//!   value's tokens, as one GEMM); or the offsets and logits alone as one packed
//!   [Nq, heads * levels * points * 3] beside the value.
//! - `refs`: [Nq, 2] f32, reference points (x, y) normalised to [0, 1].
//! - Output: [Nq, heads * head_dim], `value`'s dtype.
//!
//! Sampling location `ref + offset / (W_l, H_l)`, read like `grid_sample(bilinear, zeros,
//! align_corners=False)`: pixel `loc * (W_l, H_l) - 0.5`, corners outside the map are 0.
//!
//! One invocation per query and head, or one per four channels of them ([`Lanes`];
//! `shaders/deform_attn.wgsl`). `value` is read and the output written four channels at
//! a time where both start 16-byte aligned (`deform_attn_vec4.wgsl`, with the [`Reads`]
//! of the adapter), else element by element (`deform_attn_scalar.wgsl`).

use super::reads::Reads;
use super::rows::for_each_row;
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/deform_attn.wgsl");
const SCALAR: &str = include_str!("../../shaders/deform_attn_scalar.wgsl");
const VEC4: &str = include_str!("../../shaders/deform_attn_vec4.wgsl");

/// Most levels the kernel takes.
pub const MAX_LEVELS: usize = 4;
/// Invocations per workgroup.
const WG: u32 = 64;

/// How many invocations share one query and head.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Lanes {
    /// One sums all head_dim channels: the default, twice as fast as `Quads` on both
    /// lavapipes, where the repeated work costs more than the reads (the pixel
    /// decoder's 5376 queries, 8 heads of 32: Mesa 22.3 160-165 ms against 270-312,
    /// Mesa 26 66-76 against 133-134; `cargo bench --bench kernels -- deform`).
    #[default]
    One,
    /// One per four channels: neighbouring invocations read neighbouring channels of
    /// each sampled row, as GPUs coalesce reads, and each repeats the softmax and the
    /// sampling locations. Unmeasured on a GPU: the micro-benchmark's `deform_attn
    /// quads` case times it beside `One`.
    Quads,
}

impl Lanes {
    /// Both, for shader validation and the tests.
    pub const ALL: [Lanes; 2] = [Lanes::One, Lanes::Quads];

    /// Invocations per query and head at `head_dim`.
    fn count(self, head_dim: usize) -> usize {
        match self {
            Lanes::One => 1,
            Lanes::Quads => head_dim / 4,
        }
    }
}

/// The geometry of one deformable attention.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeformAttn {
    pub heads: usize,
    pub points: usize,
    /// (H_l, W_l) of each level, in the order of `value`'s rows.
    pub levels: Vec<(usize, usize)>,
}

impl DeformAttn {
    /// Rows of `value`: sum of H_l W_l.
    pub fn values(&self) -> usize {
        self.levels.iter().map(|(h, w)| h * w).sum()
    }

    /// Sampling points per query and head: levels x points.
    pub fn samples(&self) -> usize {
        self.levels.len() * self.points
    }

    /// Checks the four inputs' shapes; returns (Nq, head_dim).
    fn check(
        &self,
        sv: &[usize],
        so: &[usize],
        sl: &[usize],
        sr: &[usize],
    ) -> Result<(usize, usize)> {
        let (h, s) = (self.heads, self.samples());
        let bad = |d: &str| {
            shape_err(
                "deform_attn",
                format!("value {sv:?}, offsets {so:?}, logits {sl:?}, refs {sr:?}, {self:?}: {d}"),
            )
        };
        if h == 0 || self.points == 0 || self.levels.is_empty() || self.levels.len() > MAX_LEVELS {
            return Err(bad("need heads and points > 0 and 1..=4 levels"));
        }
        if self.levels.iter().any(|&(a, b)| a == 0 || b == 0) {
            return Err(bad("every level needs a non-empty map"));
        }
        if sv.len() != 2
            || sv[0] != self.values()
            || !sv[1].is_multiple_of(h)
            || !(sv[1] / h).is_multiple_of(4)
        {
            return Err(bad(
                "value must be [sum H_l W_l, heads * head_dim], head_dim a multiple of 4",
            ));
        }
        let nq = sr.first().copied().unwrap_or(0);
        if sr != [nq, 2] || nq == 0 || so != [nq, h * s * 2] || sl != [nq, h * s] {
            return Err(bad(
                "need refs [Nq, 2], offsets [Nq, heads*L*P*2], logits [Nq, heads*L*P]",
            ));
        }
        Ok((nq, sv[1] / h))
    }

    /// [`Self::check`] with the offsets and logits in one `packed` [Nq, V + 3 heads L P],
    /// after the value's V = heads * head_dim columns (`sv` `None`) or after none (the
    /// value [sum H_l W_l, V] is `sv`); also returns (Nq, head_dim) and where each starts
    /// in a row ((stride, first) of the value, the offsets, the logits).
    #[allow(clippy::type_complexity)]
    fn check_packed(
        &self,
        sv: Option<&[usize]>,
        sp: &[usize],
        sr: &[usize],
        head_dim: usize,
    ) -> Result<((usize, usize), [(usize, usize); 3])> {
        let (hs, vc) = (self.heads * self.samples(), self.heads * head_dim);
        let nq = sr.first().copied().unwrap_or(0);
        // (stride, first) of the value, where the offsets start, and the packed width.
        let (value, at, width) = match sv {
            None => ((vc + hs * 3, 0), vc, vc + hs * 3),
            Some(_) => ((vc, 0), 0, hs * 3),
        };
        // In the packed rows, the value's rows are the queries.
        if sp != [nq, width] || (sv.is_none() && nq != self.values()) {
            let rows = match sv {
                None => format!(" = the {} value rows, heads*head_dim +", self.values()),
                Some(_) => ",".into(),
            };
            return Err(shape_err(
                "deform_attn",
                format!("packed {sp:?} must be [Nq = {nq}{rows} heads*L*P*3 = {width}]"),
            ));
        }
        let dims = self.check(sv.unwrap_or(&[nq, vc]), &[nq, hs * 2], &[nq, hs], sr)?;
        Ok((dims, [value, (width, at), (width, at + hs * 2)]))
    }
}

fn source(head_dim: usize, t: DType, reads: Reads, lanes: Lanes) -> ShaderSource {
    match reads.part() {
        Some(part) => ShaderSource::new("deform_attn", "main", &[SHADER, part, VEC4]),
        None => ShaderSource::new("deform_attn", "main", &[SHADER, SCALAR]),
    }
    .u32("HEAD_DIM", head_dim as u32)
    .u32("LANES", lanes.count(head_dim) as u32)
    .alias("T", t.wgsl())
}

/// The variants at head dims 16, 32 and 64, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for d in [16, 32, 64] {
        for t in [DType::F16, DType::F32] {
            for lanes in Lanes::ALL {
                v.extend(Reads::choices(t).iter().map(|&r| source(d, t, r, lanes)));
            }
        }
    }
    v
}

/// Records the deformable attention; see the module doc for the layouts.
pub fn deform_attn(
    pb: &mut PlanBuilder,
    value: TensorId,
    offsets: TensorId,
    logits: TensorId,
    refs: TensorId,
    opt: &DeformAttn,
) -> Result<TensorId> {
    let ids = [value, offsets, logits, refs];
    deform_attn_with(pb, ids, opt, Lanes::default())
}

/// [`deform_attn`] of `[value, offsets, logits, refs]` on `lanes` invocations per query
/// and head.
pub fn deform_attn_with(
    pb: &mut PlanBuilder,
    ids: [TensorId; 4],
    opt: &DeformAttn,
    lanes: Lanes,
) -> Result<TensorId> {
    let [value, offsets, logits, refs] = ids;
    let (so, sl) = (pb.shape(offsets).to_vec(), pb.shape(logits).to_vec());
    let (nq, head_dim) = opt.check(pb.shape(value), &so, &sl, pb.shape(refs))?;
    let rows = [(opt.heads * head_dim, 0), (so[1], 0), (sl[1], 0)];
    record(pb, ids, (nq, head_dim), rows, opt, (None, lanes))
}

/// [`deform_attn`] reading the offsets and logits from one `packed` [Nq, V + heads * L *
/// P * 3]: each row's value (V = heads * head_dim columns, Nq then the value's rows), its
/// offsets, then its logits; or, with a `value` of its own, each row's offsets and logits.
pub fn deform_attn_packed(
    pb: &mut PlanBuilder,
    value: Option<TensorId>,
    packed: TensorId,
    refs: TensorId,
    opt: &DeformAttn,
    head_dim: usize,
) -> Result<TensorId> {
    let sv = value.map(|v| pb.shape(v).to_vec());
    let (sp, sr) = (pb.shape(packed), pb.shape(refs));
    let (dims, rows) = opt.check_packed(sv.as_deref(), sp, sr, head_dim)?;
    let ids = [value.unwrap_or(packed), packed, packed, refs];
    record(pb, ids, dims, rows, opt, (None, Lanes::default()))
}

/// The value [Nq, heads * head_dim], offsets and logits of a `packed` row layout
/// ([`deform_attn_packed`]'s; the CPU reference of it).
pub fn unpack(opt: &DeformAttn, packed: &HostTensor, head_dim: usize) -> [HostTensor; 3] {
    let hs = opt.heads * opt.samples();
    let mut first = 0;
    [opt.heads * head_dim, hs * 2, hs].map(|w| {
        let rows = packed.data.chunks(packed.shape[1]);
        let d = rows.flat_map(|r| &r[first..first + w]).copied().collect();
        first += w;
        HostTensor::new(&[packed.shape[0], w], d)
    })
}

/// [`deform_attn`] of (Nq, head_dim) with `reads` (`None`: [`Reads::pick`]'s) on
/// `lanes`, each value row's and each query's offsets and logits at `rows` (the row
/// stride and first element of each).
fn record(
    pb: &mut PlanBuilder,
    [value, offsets, logits, refs]: [TensorId; 4],
    (nq, head_dim): (usize, usize),
    rows: [(usize, usize); 3],
    opt: &DeformAttn,
    (reads, lanes): (Option<Reads>, Lanes),
) -> Result<TensorId> {
    let t = pb.dtype(value);
    if pb.dtype(offsets) != t || pb.dtype(logits) != t || pb.dtype(refs) != DType::F32 {
        return Err(shape_err(
            "deform_attn",
            "value, offsets and logits must share a dtype, and refs be f32",
        ));
    }
    let label = format!("deform_attn({}, {})", pb.short(value), pb.short(offsets));
    let out = pb.temp(&label, &[nq, opt.heads * head_dim], t);
    let mut params = vec![
        nq as u32,
        opt.heads as u32,
        opt.levels.len() as u32,
        opt.points as u32,
    ];
    params.extend(
        [rows[1], rows[2], rows[0]]
            .iter()
            .flat_map(|&(stride, first)| [stride as u32, first as u32]),
    );
    params.extend([0, 0]); // the level table starts 16-byte aligned
    let mut start = 0;
    for l in 0..MAX_LEVELS {
        let (h, w) = opt.levels.get(l).copied().unwrap_or((0, 0));
        params.extend([h as u32, w as u32, start as u32, 0]);
        start += h * w;
    }
    let binds = vec![
        Bind::Params(params),
        Bind::Read(value),
        Bind::Read(offsets),
        Bind::Read(logits),
        Bind::Read(refs),
        Bind::Write(out),
    ];
    let invocations = nq * opt.heads * lanes.count(head_dim);
    let groups = grid_1d(pb.ctx(), (invocations as u32).div_ceil(WG));
    // Four channels at a time only where every value row starts at a multiple of 4.
    let (stride, first) = rows[0];
    let run = match stride.is_multiple_of(4) && first.is_multiple_of(4) {
        true => head_dim,
        false => 1,
    };
    let reads = reads.unwrap_or_else(|| Reads::pick(pb, t, run, &[value, out]));
    pb.dispatch(&label, source(head_dim, t, reads, lanes), binds, groups)?;
    Ok(out)
}

/// CPU reference of [`deform_attn`], f32, in the reference's order of operations.
pub fn deform_attn_ref(
    value: &HostTensor,
    offsets: &HostTensor,
    logits: &HostTensor,
    refs: &HostTensor,
    opt: &DeformAttn,
) -> Result<HostTensor> {
    let (nq, d) = opt.check(&value.shape, &offsets.shape, &logits.shape, &refs.shape)?;
    let (heads, s, p) = (opt.heads, opt.samples(), opt.points);
    let row = heads * d;
    let mut starts = vec![0];
    for (h, w) in &opt.levels {
        starts.push(starts.last().unwrap() + h * w);
    }
    let mut out = vec![0f32; nq * row];
    for_each_row(&mut out, row, |q, o| {
        let (rx, ry) = (refs.data[2 * q], refs.data[2 * q + 1]);
        for h in 0..heads {
            let lg = &logits.data[(q * heads + h) * s..][..s];
            let mx = lg.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let den: f32 = lg.iter().map(|v| (v - mx).exp()).sum();
            let acc = &mut o[h * d..][..d];
            for (l, &(hl, wl)) in opt.levels.iter().enumerate() {
                let (fw, fh) = (wl as f32, hl as f32);
                for pt in 0..p {
                    let j = l * p + pt;
                    let a = (lg[j] - mx).exp() / den;
                    let off = &offsets.data[((q * heads + h) * s + j) * 2..][..2];
                    let x = (rx + off[0] / fw) * fw - 0.5;
                    let y = (ry + off[1] / fh) * fh - 0.5;
                    let (x0, y0) = (x.floor(), y.floor());
                    let (fx, fy) = (x - x0, y - y0);
                    for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
                        for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                            let (cx, cy) = (x0 as i64 + dx, y0 as i64 + dy);
                            if cx < 0 || cy < 0 || cx >= wl as i64 || cy >= hl as i64 {
                                continue;
                            }
                            let r = starts[l] + cy as usize * wl + cx as usize;
                            let v = &value.data[r * row + h * d..][..d];
                            for (o, v) in acc.iter_mut().zip(v) {
                                *o += a * wx * wy * v;
                            }
                        }
                    }
                }
            }
        }
    });
    Ok(HostTensor::new(&[nq, row], out))
}

/// Reference points (x + 0.5) / W, (y + 0.5) / H of every token of every level, in
/// `value`'s order: the pixel decoder's self-attention queries.
pub fn reference_points(levels: &[(usize, usize)]) -> HostTensor {
    let mut v = Vec::new();
    for &(h, w) in levels {
        for y in 0..h {
            for x in 0..w {
                v.push((x as f32 + 0.5) / w as f32);
                v.push((y as f32 + 0.5) / h as f32);
            }
        }
    }
    HostTensor::new(&[v.len() / 2, 2], v)
}

#[cfg(test)]
#[path = "deform_attn_tests.rs"]
mod tests;
