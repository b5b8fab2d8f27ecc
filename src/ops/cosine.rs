//! Cosine similarity of every row of `x` against a few vectors `v`, in f32, with
//! `F.normalize`'s eps: `y[r, j] = x_r . v_j / (max(|x_r|, 1e-12) max(|v_j|, 1e-12))`.
//! - `x`: [rows, dim], or [dim, rows] with [`CosineOpt::channels_first`]. `v`: [nv, dim].
//!   Output: [rows, nv], f32, with [`CosineOpt::then`] applied to each where given.
//! - Used for the Scene Anchor Generator's attribute logits, the score maps and OT's cost.

use super::elementwise::{define_then, then_ref, then_scale, then_variants, Unary};
use super::layout::transpose_ref;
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
}

fn source(t: DType, tv: DType, opt: CosineOpt) -> ShaderSource {
    let src = ShaderSource::new("cosine", "main", &[SHADER])
        .bool("CHANNELS_FIRST", opt.channels_first)
        .alias("T", t.wgsl())
        .alias("TV", tv.wgsl());
    define_then(src, opt.then)
}

/// Every variant [`cosine_to`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut out = Vec::new();
    for (t, tv) in ts.iter().flat_map(|&t| ts.iter().map(move |&v| (t, v))) {
        for channels_first in [false, true] {
            for then in then_variants() {
                let opt = CosineOpt {
                    channels_first,
                    then,
                };
                out.push(source(t, tv, opt));
            }
        }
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
    let (sx, sv) = (pb.shape(x).to_vec(), pb.shape(v).to_vec());
    let (rows, dim) = match (opt.channels_first, &sx[..]) {
        (false, &[r, d]) => (r, d),
        (true, &[d, r]) => (r, d),
        _ => (0, usize::MAX),
    };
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
    let label = format!("cosine({}, {})", pb.short(x), pb.short(v));
    let y = pb.temp(&label, &[rows, sv[0]], DType::F32);
    let binds = vec![
        Bind::Params(vec![
            rows as u32,
            sv[0] as u32,
            dim as u32,
            then_scale(opt.then),
        ]),
        Bind::Read(x),
        Bind::Read(v),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), ((rows * sv[0]) as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(pb.dtype(x), pb.dtype(v), opt), binds, groups)?;
    Ok(y)
}

/// CPU reference of [`cosine_to`], from [`cosine_ref`] and the layout and elementwise
/// references.
pub fn cosine_to_ref(x: &HostTensor, v: &HostTensor, opt: CosineOpt) -> HostTensor {
    let y = match opt.channels_first {
        true => cosine_ref(&transpose_ref(x, &[x.shape[1], x.shape[0]]), v),
        false => cosine_ref(x, v),
    };
    then_ref(y, opt.then)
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
        assert_close(&what, &got, &cosine_to_ref(x, v, opt), 1e-5, 1e-6);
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
            then: None,
        };
        let e = cosine_to(&mut pb, x, v, opt).unwrap_err().to_string();
        assert!(e.contains("[dim, rows]") && e.contains("[2, 9]"), "{e}");
    }
}
