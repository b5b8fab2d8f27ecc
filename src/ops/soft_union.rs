//! The soft-union prior of OT fusion: target masses nu shared by both branches, from the
//! RGB and normal score maps at one level (`_ot_fusion` with `ot_softunion`, then
//! `_compute_nu` in 'prob' mode, in the reference):
//!
//! ```text
//! p_b = softmax_k(s_b / T)            per pixel, b = rgb, sne
//! l   = log(max(p_rgb, p_sne).clamp(1e-8))
//! nu  = normalise(sum_pixels softmax_k(l / T))   (+1e-8 in the sum, then +1e-6, renormalised)
//! ```
//! - `s_rgb`, `s_sne`: [N, K] f32 score maps (pixels by classes), K <= 8. Output: [K] f32.

use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/soft_union.wgsl");

/// Most classes the kernel holds.
pub const MAX_K: usize = 8;

fn source() -> ShaderSource {
    ShaderSource::new("soft_union", "main", &[super::reduce_shader(), SHADER])
}

/// The one variant, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![source()]
}

/// Records nu from the two score maps at temperature `t`.
pub fn soft_union(
    pb: &mut PlanBuilder,
    s_rgb: TensorId,
    s_sne: TensorId,
    t: f32,
) -> Result<TensorId> {
    let (a, b) = (pb.shape(s_rgb).to_vec(), pb.shape(s_sne).to_vec());
    let ok = a.len() == 2
        && a == b
        && (1..=MAX_K).contains(&a[1])
        && a[0] > 0
        && pb.dtype(s_rgb) == DType::F32
        && pb.dtype(s_sne) == DType::F32;
    if !ok || t <= 0.0 {
        return Err(shape_err(
            "soft_union",
            format!(
                "score maps {a:?}, {b:?} must be equal f32 [N, K <= {MAX_K}] and T {t} positive"
            ),
        ));
    }
    let label = format!("soft_union({})", pb.short(s_rgb));
    let nu = pb.temp(&label, &[a[1]], DType::F32);
    let binds = vec![
        Bind::Params(vec![a[0] as u32, a[1] as u32, (1.0 / t).to_bits()]),
        Bind::Read(s_rgb),
        Bind::Read(s_sne),
        Bind::Write(nu),
    ];
    pb.dispatch(&label, source(), binds, [1, 1, 1])?;
    Ok(nu)
}

fn softmax_row(x: &[f32]) -> Vec<f32> {
    let m = x.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = x.iter().map(|v| (v - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.iter().map(|v| v / s).collect()
}

/// CPU reference of [`soft_union`], in the reference's order of operations.
pub fn soft_union_ref(s_rgb: &HostTensor, s_sne: &HostTensor, t: f32) -> HostTensor {
    let k = s_rgb.shape[1];
    let mut mass = vec![0f32; k];
    for (ra, rb) in s_rgb.data.chunks(k).zip(s_sne.data.chunks(k)) {
        let pa = softmax_row(&ra.iter().map(|v| v / t).collect::<Vec<_>>());
        let pb = softmax_row(&rb.iter().map(|v| v / t).collect::<Vec<_>>());
        let l: Vec<f32> = pa
            .iter()
            .zip(&pb)
            .map(|(x, y)| x.max(*y).max(1e-8).ln() / t)
            .collect();
        for (m, q) in mass.iter_mut().zip(softmax_row(&l)) {
            *m += q;
        }
    }
    let total: f32 = mass.iter().sum::<f32>() + 1e-8;
    let nu: Vec<f32> = mass.iter().map(|m| m / total + 1e-6).collect();
    let s: f32 = nu.iter().sum();
    HostTensor::new(&[k], nu.iter().map(|v| v / s).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    #[test]
    fn nu_matches_reference_at_the_ot_levels() {
        let mut rng = Rng::new(seed());
        // Cosine scores in [-1, 1] at T_ot = 0.1; levels 64x64, 32x32, 16x16 and an odd one.
        for n in [4096, 1024, 256, 77] {
            let a = HostTensor::new(
                &[n, 2],
                (0..2 * n).map(|_| 2.0 * rng.uniform() - 1.0).collect(),
            );
            let b = HostTensor::new(
                &[n, 2],
                (0..2 * n).map(|_| 2.0 * rng.uniform() - 1.0).collect(),
            );
            let mut pb = PlanBuilder::new(gpu());
            let (ai, bi) = (
                pb.input("s_rgb", &[n, 2], DType::F32),
                pb.input("s_sne", &[n, 2], DType::F32),
            );
            let nu = soft_union(&mut pb, ai, bi, 0.1).unwrap();
            pb.keep(nu);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(ai, &a), (bi, &b)], nu);
            let want = soft_union_ref(&a, &b, 0.1);
            // f32 throughout; sums of up to 4096 terms in a different order.
            assert_close(&format!("nu over {n} pixels"), &got, &want, 1e-5, 1e-6);
            assert!((got.data.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn mismatched_maps_are_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let a = pb.input("a", &[10, 2], DType::F32);
        let b = pb.input("b", &[9, 2], DType::F32);
        assert!(soft_union(&mut pb, a, b, 0.1)
            .unwrap_err()
            .to_string()
            .starts_with("soft_union:"));
    }
}
