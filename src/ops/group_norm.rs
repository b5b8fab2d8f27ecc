//! Group normalisation of a [C, H, W] map (GroupNorm(32) in the pixel decoder), with an
//! optional fused activation (the FPN's GN + ReLU).
//! - `x`: [C, H, W]. `gamma`, `beta`: \[C]. C must divide by `groups`.
//! - Statistics in f32 over each group's C/G channels and all pixels.
//! - One workgroup per group (`shaders/group_norm.wgsl`), reading four elements at a
//!   time ([`Reads`], `shaders/group_norm_vec4.wgsl`) where H W is a multiple of 4 and
//!   every tensor starts 16-byte aligned, else one (`group_norm_scalar.wgsl`).

use super::activation::Activation;
use super::reads::Reads;
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/group_norm.wgsl");
const SCALAR_SHADER: &str = include_str!("../../shaders/group_norm_scalar.wgsl");
const VEC4_SHADER: &str = include_str!("../../shaders/group_norm_vec4.wgsl");

fn source(t: DType, tw: DType, act: Activation, reads: Reads) -> ShaderSource {
    match reads.part() {
        Some(part) => ShaderSource::new(
            "group_norm",
            "main_vec4",
            &[super::reduce_shader(), SHADER, part, VEC4_SHADER],
        ),
        None => ShaderSource::new(
            "group_norm",
            "main",
            &[super::reduce_shader(), SHADER, SCALAR_SHADER],
        ),
    }
    .alias("T", t.wgsl())
    .alias("TW", tw.wgsl())
    .u32("ACT", act.code())
}

/// Every variant [`group_norm`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for t in [DType::F16, DType::F32] {
        for act in [
            Activation::None,
            Activation::Gelu,
            Activation::Silu,
            Activation::Relu,
        ] {
            for &r in Reads::choices(t) {
                v.push(source(t, DType::F16, act, r));
                v.push(source(t, DType::F32, act, r));
            }
        }
    }
    v
}

/// Records `act(GroupNorm(groups)(x))`.
pub fn group_norm(
    pb: &mut PlanBuilder,
    x: TensorId,
    gamma: TensorId,
    beta: TensorId,
    groups: usize,
    eps: f32,
    act: Activation,
) -> Result<TensorId> {
    record(pb, x, (gamma, beta), groups, eps, act, None)
}

/// [`group_norm`] with `reads` (`None`: [`Reads::pick`]'s).
fn record(
    pb: &mut PlanBuilder,
    x: TensorId,
    (gamma, beta): (TensorId, TensorId),
    groups: usize,
    eps: f32,
    act: Activation,
    reads: Option<Reads>,
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    if sx.len() != 3 || groups == 0 || !sx[0].is_multiple_of(groups) {
        return Err(shape_err(
            "group_norm",
            format!("x {sx:?} must be [C, H, W] with C divisible by {groups} groups"),
        ));
    }
    let c = sx[0];
    super::check_affine(pb, "group_norm", gamma, beta, c, &sx)?;
    let label = format!("group_norm({})", pb.short(x));
    let y = pb.temp(&label, &sx, pb.dtype(x));
    let params = Bind::Params(vec![
        c as u32,
        (sx[1] * sx[2]) as u32,
        groups as u32,
        eps.to_bits(),
    ]);
    let binds = vec![
        params,
        Bind::Read(x),
        Bind::Read(gamma),
        Bind::Read(beta),
        Bind::Write(y),
    ];
    let t = pb.dtype(x);
    let reads = reads.unwrap_or_else(|| Reads::pick(pb, t, sx[1] * sx[2], &[x, y]));
    pb.dispatch(
        &label,
        source(t, pb.dtype(gamma), act, reads),
        binds,
        [groups as u32, 1, 1],
    )?;
    Ok(y)
}

/// CPU reference of [`group_norm`].
pub fn group_norm_ref(
    x: &HostTensor,
    gamma: &HostTensor,
    beta: &HostTensor,
    groups: usize,
    eps: f32,
    act: Activation,
) -> HostTensor {
    let (c, hw) = (x.shape[0], x.shape[1] * x.shape[2]);
    let per = c / groups;
    let mut y = vec![0f32; x.numel()];
    for g in 0..groups {
        let span = g * per * hw..(g + 1) * per * hw;
        let xs = &x.data[span.clone()];
        let n = xs.len() as f32;
        let mean = xs.iter().sum::<f32>() / n;
        let var = xs.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + eps).sqrt();
        for (i, (out, v)) in y[span].iter_mut().zip(xs).enumerate() {
            let ch = g * per + i / hw;
            *out = act.apply((v - mean) * inv * gamma.data[ch] + beta.data[ch]);
        }
    }
    HostTensor::new(&x.shape, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    fn check(shape: [usize; 3], groups: usize, act: Activation, rng: &mut Rng) {
        let x = rng.tensor(&shape, 2.0, DType::F16);
        let (g, b) = (
            rng.tensor(&[shape[0]], 1.0, DType::F16),
            rng.tensor(&[shape[0]], 1.0, DType::F16),
        );
        let want = group_norm_ref(&x, &g, &b, groups, 1e-5, act);
        // Singly everywhere; four at a time where H W allows.
        let reads = match (shape[1] * shape[2]) % 4 {
            0 => Reads::choices(DType::F16),
            _ => &[Reads::Single][..],
        };
        for &r in reads {
            let mut pb = PlanBuilder::new(gpu());
            let xi = pb.input("x", &shape, DType::F16);
            let (gi, bi) = (
                pb.constant("g", &g, DType::F16),
                pb.constant("b", &b, DType::F16),
            );
            let y = record(&mut pb, xi, (gi, bi), groups, 1e-5, act, Some(r)).unwrap();
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            // f16 output rounding; f32 statistics over up to 131072 values.
            assert_close(
                &format!("group_norm {shape:?} G{groups} {act:?} {r:?}"),
                &got,
                &want,
                2e-3,
                2e-2,
            );
        }
    }

    #[test]
    fn matches_reference_on_odd_and_real_shapes() {
        let mut rng = Rng::new(seed());
        check([6, 7, 9], 3, Activation::None, &mut rng);
        check([64, 5, 3], 32, Activation::Relu, &mut rng);
        check([12, 3, 4], 3, Activation::Gelu, &mut rng); // four at a time, few of them
        check([256, 64, 64], 32, Activation::None, &mut rng); // input_convs at p2
        check([256, 128, 128], 32, Activation::Relu, &mut rng); // FPN output conv
    }

    #[test]
    fn channels_not_divisible_by_groups_is_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[30, 4, 4], DType::F16);
        let g = pb.input("g", &[30], DType::F16);
        let e = group_norm(&mut pb, x, g, g, 32, 1e-5, Activation::None)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("group_norm:") && e.contains("[30, 4, 4]") && e.contains("32"),
            "{e}"
        );
    }
}
