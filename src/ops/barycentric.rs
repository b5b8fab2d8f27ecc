//! Barycentric projection: each pixel's row of the row-normalised transport plan pulls the
//! target (text) features back to the pixel, `aligned = plan @ t`. With two plans (RGB and
//! normals) the result is their mean, OT-Drive's fusion with lambda = 0.5:
//! `0.5 (plan_rgb @ t + plan_sne @ t)`.
//! - `plans`: one or two [N, M] f32. `t`: [M, C]. Output: [C, N] (`out_chw`, a feature
//!   map) or [N, C], of the dtype the caller chooses (f16 from OT's f32 text: the
//!   pixel decoder's input convolutions read f16).

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/barycentric.wgsl");

fn source(two: bool, chw: bool, t: DType, ty: DType) -> ShaderSource {
    ShaderSource::new("barycentric", "main", &[SHADER])
        .bool("TWO_PLANS", two)
        .bool("OUT_CHW", chw)
        .alias("T", t.wgsl())
        .alias("TY", ty.wgsl())
}

/// Every variant [`barycentric`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for two in [false, true] {
        for chw in [false, true] {
            for t in [DType::F16, DType::F32] {
                for ty in [DType::F16, DType::F32] {
                    v.push(source(two, chw, t, ty));
                }
            }
        }
    }
    v
}

/// Records the mean barycentric projection of `plans` onto `t`, written as `out`.
pub fn barycentric(
    pb: &mut PlanBuilder,
    plans: &[TensorId],
    t: TensorId,
    out_chw: bool,
    out: DType,
) -> Result<TensorId> {
    let st = pb.shape(t).to_vec();
    let shapes: Vec<Vec<usize>> = plans.iter().map(|&p| pb.shape(p).to_vec()).collect();
    let ok = (1..=2).contains(&plans.len())
        && st.len() == 2
        && shapes
            .iter()
            .all(|s| s.len() == 2 && s[1] == st[0] && *s == shapes[0])
        && plans.iter().all(|&p| pb.dtype(p) == DType::F32);
    if !ok {
        return Err(shape_err(
            "barycentric",
            format!("plans {shapes:?} must be one or two f32 [N, M] and t {st:?} [M, C]"),
        ));
    }
    let (n, m, c) = (shapes[0][0], st[0], st[1]);
    let label = format!("barycentric({})", pb.short(plans[0]));
    let shape = if out_chw { [c, n] } else { [n, c] };
    let y = pb.temp(&label, &shape, out);
    let second = plans.get(1).map_or(Bind::Unused, |&p| Bind::Read(p));
    let binds = vec![
        Bind::Params(vec![n as u32, m as u32, c as u32]),
        Bind::Read(plans[0]),
        second,
        Bind::Read(t),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), ((n * c) as u32).div_ceil(WG_1D));
    pb.dispatch(
        &label,
        source(plans.len() == 2, out_chw, pb.dtype(t), out),
        binds,
        groups,
    )?;
    Ok(y)
}

/// CPU reference of [`barycentric`].
pub fn barycentric_ref(plans: &[&HostTensor], t: &HostTensor, out_chw: bool) -> HostTensor {
    let (n, m, c) = (plans[0].shape[0], t.shape[0], t.shape[1]);
    let w = 1.0 / plans.len() as f32;
    let mut y = vec![0f32; n * c];
    for i in 0..n {
        for ch in 0..c {
            let acc: f32 = (0..m)
                .map(|j| {
                    plans.iter().map(|p| p.data[i * m + j]).sum::<f32>() * w * t.data[j * c + ch]
                })
                .sum();
            y[if out_chw { ch * n + i } else { i * c + ch }] = acc;
        }
    }
    let shape = if out_chw { [c, n] } else { [n, c] };
    HostTensor::new(&shape, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    fn plan(n: usize, m: usize, rng: &mut Rng) -> HostTensor {
        let mut d: Vec<f32> = (0..n * m).map(|_| rng.uniform()).collect();
        for row in d.chunks_mut(m) {
            let s: f32 = row.iter().sum();
            row.iter_mut().for_each(|x| *x /= s);
        }
        HostTensor::new(&[n, m], d)
    }

    #[test]
    fn fuses_two_plans_at_the_ot_levels() {
        // p2: 64x64 pixels, 2 anchors projected to 768, from f32 text into f16 (the
        // model's); and odd shapes, one plan, [N, C], f16 and f32 text and outputs.
        let mut rng = Rng::new(seed());
        let (f16, f32) = (DType::F16, DType::F32);
        for (n, m, c, two, chw, tt, out) in [
            (4096, 2, 768, true, true, f32, f16),
            (37, 3, 5, false, false, f16, f16),
            (256, 2, 768, true, false, f16, f32),
            (37, 3, 5, true, true, f32, f32),
        ] {
            let pa = plan(n, m, &mut rng);
            let pbp = plan(n, m, &mut rng);
            let t = rng.tensor(&[m, c], 1.0, tt);
            let mut pb = PlanBuilder::new(gpu());
            let ai = pb.input("plan_rgb", &[n, m], DType::F32);
            let bi = pb.input("plan_sne", &[n, m], DType::F32);
            let ti = pb.constant("t", &t, tt);
            let plans = if two { vec![ai, bi] } else { vec![ai] };
            let y = barycentric(&mut pb, &plans, ti, chw, out).unwrap();
            assert_eq!(pb.dtype(y), out);
            pb.keep(y);
            let built = pb.finish().unwrap();
            let got = run_plan(&built, &[(ai, &pa), (bi, &pbp)], y);
            let refs: Vec<&HostTensor> = if two { vec![&pa, &pbp] } else { vec![&pa] };
            // Convex combinations of values |t| < 4 or so in f32: an f16 output is one
            // rounding (2^-11 relative, 4e-3 absolute at 8); f32 ones are f32 sums of M
            // terms (1e-6 relative).
            let (rel, abs) = if out == f16 {
                (1e-3, 4e-3)
            } else {
                (1e-6, 1e-5)
            };
            assert_close(
                &format!("barycentric {n}x{m}x{c} two={two} {tt:?} -> {out:?}"),
                &got,
                &barycentric_ref(&refs, &t, chw),
                rel,
                abs,
            );
        }
    }

    #[test]
    fn mismatched_atoms_are_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let p = pb.input("p", &[10, 2], DType::F32);
        let t = pb.input("t", &[3, 8], DType::F16);
        let e = barycentric(&mut pb, &[p], t, true, DType::F16)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("barycentric:") && e.contains("[3, 8]"), "{e}");
    }
}
