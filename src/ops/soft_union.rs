//! The soft-union prior of OT fusion: target masses nu shared by both branches, from the
//! RGB and normal score maps at one level (`_ot_fusion` with `ot_softunion`, then
//! `_compute_nu` in 'prob' mode, in the reference):
//!
//! ```text
//! p_b = softmax_k(s_b / T)            per pixel, b = rgb, sne
//! l   = log(max(p_rgb, p_sne).clamp(1e-8))
//! nu  = normalise(sum_pixels softmax_k(l / T))   (+1e-8 in the sum, then +1e-6, renormalised)
//! ```
//! - `s_rgb`, `s_sne`: [N, K] f32 score maps (pixels by classes), K <= 8; or both in one
//!   [2K, N] ([`soft_union_maps`]: RGB's K class maps, then the normals'). Output: \[K]
//!   f32.

use super::layout::transpose_ref;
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
    let ok = a.len() == 2 && a == b && pb.dtype(s_sne) == DType::F32;
    check(ok && pb.dtype(s_rgb) == DType::F32, &a, t, || {
        format!("score maps {a:?}, {b:?} must be equal f32 [N, K <= {MAX_K}]")
    })?;
    let (n, k) = (a[0], a[1]);
    record(pb, [s_rgb, s_sne], (n, k), [k, 1, 0], t)
}

/// [`soft_union`] of both branches' class maps in one `maps` [2K, N] (RGB's, then the
/// normals'), as one resize of both writes them.
pub fn soft_union_maps(pb: &mut PlanBuilder, maps: TensorId, t: f32) -> Result<TensorId> {
    let s = pb.shape(maps).to_vec();
    let ok = s.len() == 2 && s[0].is_multiple_of(2) && pb.dtype(maps) == DType::F32;
    let nk = [
        s.get(1).copied().unwrap_or(0),
        s.first().copied().unwrap_or(0) / 2,
    ];
    check(ok, &nk, t, || {
        format!("score maps {s:?} must be f32 [2K, N], K <= {MAX_K}")
    })?;
    let (n, k) = (nk[0], nk[1]);
    record(pb, [maps, maps], (n, k), [1, n, k * n], t)
}

/// An error from `what` unless `ok`, `nk` = [N, K] with 1 <= K <= MAX_K, N > 0, and the
/// temperature positive.
fn check(ok: bool, nk: &[usize], t: f32, what: impl Fn() -> String) -> Result<()> {
    if ok && nk[0] > 0 && (1..=MAX_K).contains(&nk[1]) && t > 0.0 {
        return Ok(());
    }
    Err(shape_err(
        "soft_union",
        format!("{}, and T {t} positive", what()),
    ))
}

/// The dispatch: map b's (pixel i, class c) at `at[2] b + at[0] i + at[1] c`.
fn record(
    pb: &mut PlanBuilder,
    [s_rgb, s_sne]: [TensorId; 2],
    (n, k): (usize, usize),
    at: [usize; 3],
    t: f32,
) -> Result<TensorId> {
    let label = format!("soft_union({})", pb.short(s_rgb));
    let nu = pb.temp(&label, &[k], DType::F32);
    let mut params = vec![n as u32, k as u32, (1.0 / t).to_bits(), 0];
    params.extend(at.map(|v| v as u32));
    let binds = vec![
        Bind::Params(params),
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

/// CPU reference of [`soft_union_maps`]: [`soft_union_ref`] of the two halves as
/// [N, K] maps.
pub fn soft_union_maps_ref(maps: &HostTensor, t: f32) -> HostTensor {
    let (k2, n) = (maps.shape[0], maps.shape[1]);
    let half = |h: usize| {
        let rows = HostTensor::new(
            &[k2 / 2, n],
            maps.data[h * n * k2 / 2..][..n * k2 / 2].to_vec(),
        );
        transpose_ref(&rows, &[n, k2 / 2])
    };
    soft_union_ref(&half(0), &half(1), t)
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
    fn both_class_maps_in_one_tensor_give_the_same_nu() {
        // OT's levels as one resize of both score maps writes them, [2 anchors, pixels]:
        // 64x64 and an odd 77, then 3 classes. The same arithmetic as `soft_union`'s, so
        // its bound.
        let mut rng = Rng::new(seed());
        for (n, k) in [(4096, 2), (77, 3)] {
            let maps = HostTensor::new(
                &[2 * k, n],
                (0..2 * k * n).map(|_| 2.0 * rng.uniform() - 1.0).collect(),
            );
            let mut pb = PlanBuilder::new(gpu());
            let mi = pb.input("maps", &[2 * k, n], DType::F32);
            let nu = soft_union_maps(&mut pb, mi, 0.1).unwrap();
            pb.keep(nu);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(mi, &maps)], nu);
            let want = soft_union_maps_ref(&maps, 0.1);
            assert_close(
                &format!("nu of maps over {n} pixels"),
                &got,
                &want,
                1e-5,
                1e-6,
            );
        }
        let mut pb = PlanBuilder::new(gpu());
        let odd = pb.input("odd", &[3, 10], DType::F32);
        let e = soft_union_maps(&mut pb, odd, 0.1).unwrap_err().to_string();
        assert!(e.starts_with("soft_union:") && e.contains("[3, 10]"), "{e}");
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
