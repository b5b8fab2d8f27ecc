//! Softmax over the last axis of `x * scale`, in f32.
//! - `x`: [..., cols], f16 or f32. Output: same shape, dtype chosen by the caller.
//! - Two kernels ([`RowKernel`]): `Workgroup` (`shaders/softmax.wgsl`, the fallback) and
//!   `Subgroup` (`shaders/softmax_subgroup.wgsl`), which `Auto` picks where the adapter
//!   has subgroups.

use super::RowKernel;
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/softmax.wgsl");
const SUBGROUP_SHADER: &str = include_str!("../../shaders/softmax_subgroup.wgsl");

fn source(kernel: RowKernel, t: DType, ty: DType) -> ShaderSource {
    let src = match kernel {
        RowKernel::Subgroup => ShaderSource::new(
            "softmax",
            "main_sg",
            &[super::reduce_shader(), SHADER, SUBGROUP_SHADER],
        ),
        _ => ShaderSource::new("softmax", "main", &[super::reduce_shader(), SHADER]),
    };
    src.alias("T", t.wgsl()).alias("TY", ty.wgsl())
}

/// Every variant [`softmax`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut v = Vec::new();
    for kernel in [RowKernel::Workgroup, RowKernel::Subgroup] {
        for t in ts {
            for y in ts {
                v.push(source(kernel, t, y));
            }
        }
    }
    v
}

/// Records `softmax(x * scale)` over the last axis, output in `out`.
pub fn softmax(pb: &mut PlanBuilder, x: TensorId, scale: f32, out: DType) -> Result<TensorId> {
    softmax_with(pb, x, scale, out, RowKernel::Auto)
}

/// [`softmax`] on `kernel` (`Subgroup` without subgroups is an error).
pub fn softmax_with(
    pb: &mut PlanBuilder,
    x: TensorId,
    scale: f32,
    out: DType,
    kernel: RowKernel,
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let cols = *sx
        .last()
        .ok_or_else(|| shape_err("softmax", "x is a scalar"))?;
    if cols == 0 {
        return Err(shape_err(
            "softmax",
            format!("x {sx:?} has an empty last axis"),
        ));
    }
    let rows = sx.iter().product::<usize>() / cols;
    let label = format!("softmax({})", pb.short(x));
    let y = pb.temp(&label, &sx, out);
    let binds = vec![
        Bind::Params(vec![rows as u32, cols as u32, scale.to_bits()]),
        Bind::Read(x),
        Bind::Write(y),
    ];
    let kernel = kernel.resolve(pb.ctx(), "softmax")?;
    let groups = kernel.groups(pb.ctx(), rows);
    pb.dispatch(&label, source(kernel, pb.dtype(x), out), binds, groups)?;
    Ok(y)
}

/// CPU reference of [`softmax`].
pub fn softmax_ref(x: &HostTensor, scale: f32) -> HostTensor {
    let cols = *x.shape.last().unwrap();
    let mut y = Vec::with_capacity(x.numel());
    for row in x.data.chunks(cols) {
        let m = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
        let e: Vec<f32> = row.iter().map(|&v| (v * scale - m).exp()).collect();
        let s: f32 = e.iter().sum();
        y.extend(e.iter().map(|v| v / s));
    }
    HostTensor::new(&x.shape, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    /// One input on every kernel the adapter runs, against the reference.
    fn check(shape: &[usize], scale: f32, out: DType, rel: f64, rng: &mut Rng) {
        let x = rng.tensor(shape, 4.0, DType::F16);
        for k in RowKernel::available(gpu()) {
            let mut pb = PlanBuilder::new(gpu());
            let xi = pb.input("x", shape, DType::F16);
            let y = softmax_with(&mut pb, xi, scale, out, k).unwrap();
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            assert_close(
                &format!("softmax {k:?} {shape:?} x{scale} -> {out:?}"),
                &got,
                &softmax_ref(&x, scale),
                rel,
                1e-3,
            );
        }
    }

    #[test]
    fn matches_reference_on_odd_and_real_shapes() {
        let mut rng = Rng::new(seed());
        // f32 output: only summation order differs.
        check(&[3, 5, 7], 1.0, DType::F32, 1e-5, &mut rng);
        check(&[9, 3], 1.0, DType::F32, 1e-5, &mut rng); // fewer columns than lanes
        check(&[4, 1000], 0.125, DType::F32, 1e-5, &mut rng);
        // f16 output: one rounding, 2^-11 relative.
        check(&[12 * 1025, 1025], 0.125, DType::F16, 1e-3, &mut rng); // EVA02 attention rows
        check(&[2, 5376], 1.0, DType::F16, 1e-3, &mut rng);
    }

    #[test]
    fn rows_sum_to_one_for_large_logits() {
        // exp would overflow without the max subtraction.
        let x = HostTensor::new(&[1, 3], vec![1000.0, 999.0, -1000.0]);
        for k in RowKernel::available(gpu()) {
            let mut pb = PlanBuilder::new(gpu());
            let xi = pb.input("x", &[1, 3], DType::F32);
            let y = softmax_with(&mut pb, xi, 1.0, DType::F32, k).unwrap();
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            assert_close(
                &format!("softmax {k:?} of large logits"),
                &got,
                &softmax_ref(&x, 1.0),
                1e-6,
                1e-6,
            );
        }
    }
}
