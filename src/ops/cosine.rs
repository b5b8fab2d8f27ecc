//! Cosine similarity of every row of `x` against a few vectors `v`, in f32, with
//! `F.normalize`'s eps: `y[r, j] = x_r . v_j / (max(|x_r|, 1e-12) max(|v_j|, 1e-12))`.
//! - `x`: [rows, dim]. `v`: [nv, dim]. Output: [rows, nv], f32.
//! - Used for the Scene Anchor Generator's attribute logits and the score maps.

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/cosine.wgsl");
const EPS: f32 = 1e-12;

fn source(t: DType, tv: DType) -> ShaderSource {
    ShaderSource::new("cosine", "main", &[SHADER])
        .alias("T", t.wgsl())
        .alias("TV", tv.wgsl())
}

/// Every variant [`cosine`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    ts.iter()
        .flat_map(|&t| ts.iter().map(move |&v| source(t, v)))
        .collect()
}

/// Records the [rows, nv] cosine similarities.
pub fn cosine(pb: &mut PlanBuilder, x: TensorId, v: TensorId) -> Result<TensorId> {
    let (sx, sv) = (pb.shape(x).to_vec(), pb.shape(v).to_vec());
    if sx.len() != 2 || sv.len() != 2 || sx[1] != sv[1] {
        return Err(shape_err(
            "cosine",
            format!("x {sx:?} and v {sv:?} must be [rows, dim] and [nv, dim]"),
        ));
    }
    let label = format!("cosine({}, {})", pb.short(x), pb.short(v));
    let y = pb.temp(&label, &[sx[0], sv[0]], DType::F32);
    let binds = vec![
        Bind::Params(vec![sx[0] as u32, sv[0] as u32, sx[1] as u32]),
        Bind::Read(x),
        Bind::Read(v),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), ((sx[0] * sv[0]) as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(pb.dtype(x), pb.dtype(v)), binds, groups)?;
    Ok(y)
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

    #[test]
    fn matches_reference_including_a_zero_row() {
        let mut rng = Rng::new(seed());
        // Score maps: 1024 visual embeddings of 512 against the 2 text embeddings; and an
        // odd shape whose first row is zero (cosine 0 thanks to the eps, not NaN).
        for (rows, nv, dim) in [(1024, 2, 512), (37, 3, 19)] {
            let mut x = rng.tensor(&[rows, dim], 1.0, DType::F16);
            x.data[..dim].iter_mut().for_each(|v| *v = 0.0);
            let v = rng.tensor(&[nv, dim], 1.0, DType::F32);
            let mut pb = PlanBuilder::new(gpu());
            let xi = pb.input("x", &[rows, dim], DType::F16);
            let vi = pb.constant("v", &v, DType::F32);
            let y = cosine(&mut pb, xi, vi).unwrap();
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            // f32 throughout: only summation order differs.
            assert_close(
                &format!("cosine {rows}x{dim} vs {nv}"),
                &got,
                &cosine_ref(&x, &v),
                1e-5,
                1e-6,
            );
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
    }
}
