//! Layer normalisation over the last axis.
//! - `x`: [..., dim], f16 or f32. `gamma`, `beta`: [dim].
//! - Statistics in f32; eps from the config (EVA02 uses 1e-6, PyTorch's default 1e-5).

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/layer_norm.wgsl");

fn source(t: DType, tw: DType) -> ShaderSource {
    ShaderSource::new("layer_norm", "main", &[super::reduce_shader(), SHADER])
        .alias("T", t.wgsl())
        .alias("TW", tw.wgsl())
}

/// Every variant [`layer_norm`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    ts.iter()
        .flat_map(|&t| ts.iter().map(move |&w| source(t, w)))
        .collect()
}

/// Records `y = (x - mean) / sqrt(var + eps) * gamma + beta` per row.
pub fn layer_norm(
    pb: &mut PlanBuilder,
    x: TensorId,
    gamma: TensorId,
    beta: TensorId,
    eps: f32,
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let dim = *sx
        .last()
        .ok_or_else(|| shape_err("layer_norm", "x is a scalar"))?;
    super::check_affine(pb, "layer_norm", gamma, beta, dim, &sx)?;
    let rows = sx.iter().product::<usize>() / dim.max(1);
    let label = format!("layer_norm({})", pb.short(x));
    let y = pb.temp(&label, &sx, pb.dtype(x));
    let params = Bind::Params(vec![rows as u32, dim as u32, eps.to_bits()]);
    let binds = vec![
        params,
        Bind::Read(x),
        Bind::Read(gamma),
        Bind::Read(beta),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), rows as u32);
    pb.dispatch(&label, source(pb.dtype(x), pb.dtype(gamma)), binds, groups)?;
    Ok(y)
}

/// CPU reference of [`layer_norm`], two-pass statistics.
pub fn layer_norm_ref(
    x: &HostTensor,
    gamma: &HostTensor,
    beta: &HostTensor,
    eps: f32,
) -> HostTensor {
    let dim = *x.shape.last().unwrap();
    let mut y = Vec::with_capacity(x.numel());
    for row in x.data.chunks(dim) {
        let mean = row.iter().sum::<f32>() / dim as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / dim as f32;
        let inv = 1.0 / (var + eps).sqrt();
        y.extend(
            row.iter()
                .enumerate()
                .map(|(i, v)| (v - mean) * inv * gamma.data[i] + beta.data[i]),
        );
    }
    HostTensor::new(&x.shape, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    fn check(shape: &[usize], eps: f32, rng: &mut Rng) {
        let dim = *shape.last().unwrap();
        // An offset mean checks that the variance is taken about the mean.
        let mut x = rng.tensor(shape, 2.0, DType::F16);
        x.data
            .iter_mut()
            .for_each(|v| *v = half::f16::from_f32(*v + 3.0).to_f32());
        let (g, b) = (
            rng.tensor(&[dim], 1.0, DType::F16),
            rng.tensor(&[dim], 1.0, DType::F16),
        );
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", shape, DType::F16);
        let (gi, bi) = (
            pb.constant("g", &g, DType::F16),
            pb.constant("b", &b, DType::F16),
        );
        let y = layer_norm(&mut pb, xi, gi, bi, eps).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        // f16 output rounding of O(3) values; f32 statistics.
        assert_close(
            &format!("layer_norm {shape:?}"),
            &got,
            &layer_norm_ref(&x, &g, &b, eps),
            2e-3,
            2e-2,
        );
    }

    #[test]
    fn matches_reference_on_odd_and_real_shapes() {
        let mut rng = Rng::new(seed());
        check(&[3, 7, 37], 1e-5, &mut rng);
        check(&[5, 300], 1e-6, &mut rng);
        check(&[1025, 768], 1e-6, &mut rng); // EVA02 block norms
        check(&[5376, 256], 1e-5, &mut rng); // pixel decoder
    }

    #[test]
    fn wrong_gamma_is_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[4, 8], DType::F16);
        let g = pb.input("g", &[7], DType::F16);
        let e = layer_norm(&mut pb, x, g, g, 1e-5).unwrap_err().to_string();
        assert!(
            e.starts_with("layer_norm:") && e.contains("[7]") && e.contains("[4, 8]"),
            "{e}"
        );
    }
}
