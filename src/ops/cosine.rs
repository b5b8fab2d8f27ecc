//! Cosine similarity of every row of `x` against a few vectors `v`, in f32, with
//! `F.normalize`'s eps: `y[r, j] = x_r . v_j / (max(|x_r|, 1e-12) max(|v_j|, 1e-12))`.
//! - `x`: [rows, dim], or [dim, rows] with [`CosineOpt::channels_first`]. `v`: [nv, dim].
//!   Output: [rows, nv], or [nv, rows] with [`CosineOpt::out_maps`], f32, with
//!   [`CosineOpt::then`] applied to each, or each row's [`CosineOpt::softmax`], where
//!   given.
//! - [`cosine_pair`]: two `x` of one shape against the same `v` in one dispatch, their
//!   outputs one after the other ([2 rows, nv], or [2 nv, rows] as maps).
//! - Used for the Scene Anchor Generator's attribute logits, the score maps and OT's cost.

use super::elementwise::{define_then, then_ref, then_scale, then_variants, Unary};
use super::layout::transpose_ref;
use super::softmax::softmax_ref;
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/cosine.wgsl");
const EPS: f32 = 1e-12;

/// How [`cosine_to`] reads `x` and what it applies to each similarity.
#[derive(Clone, Copy, Debug, Default)]
pub struct CosineOpt {
    /// `x` is [dim, rows]: a [C, H, W] map's pixels, viewed [C, H W].
    pub channels_first: bool,
    /// Applied to each similarity in the same dispatch (OT's cost, `OneMinus`).
    pub then: Option<Unary>,
    /// The output is [nv, rows]: one map of `x`'s rows per vector (the score maps).
    pub out_maps: bool,
    /// `softmax(y * s)` over each row's nv similarities, in place of `then` (the Scene
    /// Anchor Generator's attribute distributions, `s = 1 / tau`); one invocation a row.
    pub softmax: Option<f32>,
}

impl CosineOpt {
    /// The scale word of the kernel's params: the softmax's, else `then`'s.
    fn scale(&self) -> u32 {
        match self.softmax {
            Some(s) => s.to_bits(),
            None => then_scale(self.then),
        }
    }
}

fn source(t: DType, tv: DType, opt: CosineOpt, pair: bool) -> ShaderSource {
    let src = ShaderSource::new("cosine", "main", &[SHADER])
        .bool("PAIR", pair)
        .bool("CHANNELS_FIRST", opt.channels_first)
        .bool("OUT_MAPS", opt.out_maps)
        .bool("SOFTMAX", opt.softmax.is_some())
        .alias("T", t.wgsl())
        .alias("TV", tv.wgsl());
    define_then(src, opt.then)
}

/// Every variant [`cosine_to`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut out = Vec::new();
    for (t, tv) in ts.iter().flat_map(|&t| ts.iter().map(move |&v| (t, v))) {
        for (channels_first, out_maps) in [(false, false), (true, false), (false, true)] {
            for then in then_variants() {
                let opt = CosineOpt {
                    channels_first,
                    then,
                    out_maps,
                    softmax: None,
                };
                out.extend([false, true].map(|pair| source(t, tv, opt, pair)));
            }
        }
        let softmax = CosineOpt {
            softmax: Some(1.0),
            ..Default::default()
        };
        out.push(source(t, tv, softmax, false));
    }
    out
}

/// Records the [rows, nv] cosine similarities of `x`'s rows.
pub fn cosine(pb: &mut PlanBuilder, x: TensorId, v: TensorId) -> Result<TensorId> {
    cosine_to(pb, x, v, CosineOpt::default())
}

/// Records the [rows, nv] cosine similarities read and transformed as `opt` says.
pub fn cosine_to(
    pb: &mut PlanBuilder,
    x: TensorId,
    v: TensorId,
    opt: CosineOpt,
) -> Result<TensorId> {
    record(pb, [x, x], false, v, opt)
}

/// [`cosine_to`] of both `x` (of one shape and dtype) in one dispatch: the first's
/// output, then the second's, [2 rows, nv] or with [`CosineOpt::out_maps`] [2 nv, rows]
/// (not with [`CosineOpt::softmax`]).
pub fn cosine_pair(
    pb: &mut PlanBuilder,
    x: [TensorId; 2],
    v: TensorId,
    opt: CosineOpt,
) -> Result<TensorId> {
    if pb.shape(x[0]) != pb.shape(x[1]) || pb.dtype(x[0]) != pb.dtype(x[1]) {
        return Err(shape_err(
            "cosine",
            format!(
                "a pair of x {:?} {:?} and {:?} {:?} must match",
                pb.shape(x[0]),
                pb.dtype(x[0]),
                pb.shape(x[1]),
                pb.dtype(x[1])
            ),
        ));
    }
    record(pb, x, true, v, opt)
}

/// [`cosine_to`] of `x[0]`, and of `x[1]` after it where `pair`.
fn record(
    pb: &mut PlanBuilder,
    x: [TensorId; 2],
    pair: bool,
    v: TensorId,
    opt: CosineOpt,
) -> Result<TensorId> {
    let [x, x2] = x;
    let (sx, sv) = (pb.shape(x).to_vec(), pb.shape(v).to_vec());
    let (rows, dim) = match (opt.channels_first, &sx[..]) {
        (false, &[r, d]) => (r, d),
        (true, &[d, r]) => (r, d),
        _ => (0, usize::MAX),
    };
    if opt.softmax.is_some() && opt.then.is_some() {
        return Err(shape_err("cosine", "a softmax and an op after it"));
    }
    if sv.len() != 2 || sv[1] != dim {
        let layout = if opt.channels_first {
            "[dim, rows]"
        } else {
            "[rows, dim]"
        };
        return Err(shape_err(
            "cosine",
            format!("x {sx:?} and v {sv:?} must be {layout} and [nv, dim]"),
        ));
    }
    if pair && opt.softmax.is_some() {
        return Err(shape_err("cosine", "a softmax of a pair"));
    }
    let label = match pair {
        true => format!("cosine({}, {}, {})", pb.short(x), pb.short(x2), pb.short(v)),
        false => format!("cosine({}, {})", pb.short(x), pb.short(v)),
    };
    let n = 1 + pair as usize;
    let shape = if opt.out_maps {
        [n * sv[0], rows]
    } else {
        [n * rows, sv[0]]
    };
    let y = pb.temp(&label, &shape, DType::F32);
    let binds = vec![
        Bind::Params(vec![rows as u32, sv[0] as u32, dim as u32, opt.scale()]),
        Bind::Read(x),
        Bind::Read(v),
        Bind::Write(y),
        if pair { Bind::Read(x2) } else { Bind::Unused },
    ];
    let threads = if opt.softmax.is_some() {
        rows
    } else {
        n * rows * sv[0]
    };
    let groups = grid_1d(pb.ctx(), (threads as u32).div_ceil(WG_1D));
    let src = source(pb.dtype(x), pb.dtype(v), opt, pair);
    pb.dispatch(&label, src, binds, groups)?;
    Ok(y)
}

/// CPU reference of [`cosine_to`], from [`cosine_ref`] and the layout and elementwise
/// references.
pub fn cosine_to_ref(x: &HostTensor, v: &HostTensor, opt: CosineOpt) -> HostTensor {
    let y = match opt.channels_first {
        true => cosine_ref(&transpose_ref(x, &[x.shape[1], x.shape[0]]), v),
        false => cosine_ref(x, v),
    };
    let y = match opt.softmax {
        Some(s) => softmax_ref(&y, s),
        None => then_ref(y, opt.then),
    };
    match opt.out_maps {
        true => transpose_ref(&y, &[y.shape[1], y.shape[0]]),
        false => y,
    }
}

/// CPU reference of [`cosine_pair`]: both outputs of [`cosine_to_ref`], one after the
/// other.
pub fn cosine_pair_ref(x: [&HostTensor; 2], v: &HostTensor, opt: CosineOpt) -> HostTensor {
    let (a, b) = (cosine_to_ref(x[0], v, opt), cosine_to_ref(x[1], v, opt));
    let mut shape = a.shape.clone();
    shape[0] *= 2;
    HostTensor::new(&shape, [a.data, b.data].concat())
}

/// CPU reference of [`cosine`].
pub fn cosine_ref(x: &HostTensor, v: &HostTensor) -> HostTensor {
    let dim = x.shape[1];
    let norm = |r: &[f32]| r.iter().map(|a| a * a).sum::<f32>().sqrt().max(EPS);
    let mut y = Vec::with_capacity(x.shape[0] * v.shape[0]);
    for xr in x.data.chunks(dim) {
        for vr in v.data.chunks(dim) {
            let dot: f32 = xr.iter().zip(vr).map(|(a, b)| a * b).sum();
            y.push(dot / (norm(xr) * norm(vr)));
        }
    }
    HostTensor::new(&[x.shape[0], v.shape[0]], y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    /// Runs [`cosine_to`] of an f16 `x` against f32 `v` and compares it with
    /// [`cosine_to_ref`]: f32 throughout, so only the summation order differs (and 1 - cos
    /// adds one f32 rounding of values <= 2).
    fn check(x: &HostTensor, v: &HostTensor, opt: CosineOpt) {
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &x.shape, DType::F16);
        let vi = pb.constant("v", v, DType::F32);
        let y = cosine_to(&mut pb, xi, vi, opt).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, x)], y);
        let what = format!("{opt:?} x {:?} v {:?}", x.shape, v.shape);
        // A softmax scales the cosines' error by its factor, and a probability moves by
        // at most that much.
        let abs = 1e-6 * opt.softmax.map_or(1.0, |s| s.max(1.0)) as f64;
        assert_close(&what, &got, &cosine_to_ref(x, v, opt), 1e-5, abs);
    }

    #[test]
    fn matches_reference_including_a_zero_row() {
        let mut rng = Rng::new(seed());
        // Score maps: 1024 visual embeddings of 512 against the 2 text embeddings; and an
        // odd shape whose first row is zero (cosine 0 thanks to the eps, not NaN).
        for (rows, nv, dim) in [(1024, 2, 512), (37, 3, 19)] {
            let mut x = rng.tensor(&[rows, dim], 1.0, DType::F16);
            x.data[..dim].iter_mut().for_each(|v| *v = 0.0);
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            check(&x, &v, CosineOpt::default());
        }
    }

    #[test]
    fn attribute_softmax_matches_cosine_then_softmax() {
        // The Scene Anchor Generator: the CLS embedding of 512 against 7 weather texts at
        // 1 / tau = 14.3 (CLIP's tau 0.07); and 37 odd rows of 19 against 3, as maps.
        let mut rng = Rng::new(seed());
        for (rows, nv, dim, scale, out_maps) in
            [(1, 7, 512, 1.0 / 0.07, false), (37, 3, 19, 2.0, true)]
        {
            let x = rng.tensor(&[rows, dim], 1.0, DType::F16);
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            let opt = CosineOpt {
                softmax: Some(scale),
                out_maps,
                ..Default::default()
            };
            check(&x, &v, opt);
        }
    }

    #[test]
    fn a_pair_matches_both_references_one_after_the_other() {
        // OT's two costs at p2 (64 x 64 pixels of 256 against 2 anchors) and the two score
        // maps (1024 tokens of 512, as maps); odd shapes of each. One pass of the same
        // arithmetic per element as `check`'s, so its bound.
        let mut rng = Rng::new(seed());
        let cost = CosineOpt {
            channels_first: true,
            then: Some(Unary::OneMinus),
            ..Default::default()
        };
        let maps = CosineOpt {
            out_maps: true,
            ..Default::default()
        };
        for (shape, nv, opt) in [
            ([256, 4096], 2, cost),
            ([7, 45], 3, cost),
            ([1024, 512], 2, maps),
            ([37, 19], 3, maps),
        ] {
            let dim = if opt.channels_first {
                shape[0]
            } else {
                shape[1]
            };
            let (a, b) = (
                rng.tensor(&shape, 1.0, DType::F16),
                rng.tensor(&shape, 1.0, DType::F16),
            );
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            let mut pb = PlanBuilder::new(gpu());
            let (ai, bi) = (
                pb.input("a", &shape, DType::F16),
                pb.input("b", &shape, DType::F16),
            );
            let vi = pb.constant("v", &v, DType::F32);
            let y = cosine_pair(&mut pb, [ai, bi], vi, opt).unwrap();
            assert_eq!(pb.len(), 1);
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(ai, &a), (bi, &b)], y);
            let what = format!("pair {opt:?} x {shape:?} v {nv}");
            assert_close(&what, &got, &cosine_pair_ref([&a, &b], &v, opt), 1e-5, 1e-6);
        }
    }

    #[test]
    fn score_maps_are_written_one_per_vector() {
        // The encoder's score maps: 1024 tokens of 512 against 2 anchors, as [2, 1024];
        // and an odd 37 x 19 against 3.
        let mut rng = Rng::new(seed());
        for (rows, nv, dim) in [(1024, 2, 512), (37, 3, 19)] {
            let x = rng.tensor(&[rows, dim], 1.0, DType::F16);
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            let opt = CosineOpt {
                out_maps: true,
                ..Default::default()
            };
            check(&x, &v, opt);
        }
    }

    #[test]
    fn channels_first_with_the_cost_op_matches_the_composed_reference() {
        // OT's cost: 1 - cos of every pixel of a [C, H, W] map (viewed [C, H W]) with the
        // anchors: at p1's 128 x 128 x 256 against 2, and an odd 7 x 45 against 3.
        let mut rng = Rng::new(seed());
        for (dim, rows, nv) in [(256, 16384, 2), (7, 45, 3)] {
            let x = rng.tensor(&[dim, rows], 1.0, DType::F16);
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            let opt = CosineOpt {
                channels_first: true,
                then: Some(Unary::OneMinus),
                ..Default::default()
            };
            check(&x, &v, opt);
        }
    }

    #[test]
    fn mismatched_dims_are_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[4, 8], DType::F16);
        let v = pb.input("v", &[2, 9], DType::F16);
        let e = cosine(&mut pb, x, v).unwrap_err().to_string();
        assert!(
            e.starts_with("cosine:") && e.contains("[4, 8]") && e.contains("[2, 9]"),
            "{e}"
        );
        let opt = CosineOpt {
            channels_first: true,
            ..Default::default()
        };
        let e = cosine_to(&mut pb, x, v, opt).unwrap_err().to_string();
        assert!(e.contains("[dim, rows]") && e.contains("[2, 9]"), "{e}");
        let both = CosineOpt {
            softmax: Some(1.0),
            then: Some(Unary::OneMinus),
            ..Default::default()
        };
        let v = pb.input("v8", &[2, 8], DType::F16);
        let e = cosine_to(&mut pb, x, v, both).unwrap_err().to_string();
        assert!(e.contains("softmax"), "{e}");
        let x5 = pb.input("x5", &[5, 8], DType::F16);
        let e = cosine_pair(&mut pb, [x, x5], v, CosineOpt::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("[4, 8]") && e.contains("[5, 8]"), "{e}");
        let softmax = CosineOpt {
            softmax: Some(1.0),
            ..Default::default()
        };
        let e = cosine_pair(&mut pb, [x, x], v, softmax)
            .unwrap_err()
            .to_string();
        assert!(e.contains("softmax of a pair"), "{e}");
    }
}
