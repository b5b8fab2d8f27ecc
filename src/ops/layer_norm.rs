//! Layer normalisation over the last axis.
//! - `x`: [..., dim], f16 or f32. `gamma`, `beta`: [dim]. Output: `x`'s shape, f16 or
//!   f32 (`out`, default `x`'s dtype).
//! - Statistics in f32; eps from the config (EVA02 uses 1e-6, PyTorch's default 1e-5).
//! - [`swiglu_layer_norm`] normalises `silu(x) * gate` (x and gate of one shape and
//!   dtype), computed as the rows are read: EVA02's MLP norm without its input in memory.
//! - Two kernels ([`RowKernel`]): `Workgroup` (`shaders/layer_norm.wgsl`, the fallback)
//!   and `Subgroup` (`shaders/layer_norm_subgroup.wgsl`), which `Auto` picks where the
//!   adapter has subgroups. Where dim is a multiple of 4 and every tensor is 16-byte
//!   aligned, `Subgroup` reads four elements at a time ([`Reads`]) and holds the row in
//!   registers, so that it reads it once (`shaders/layer_norm_rows4.wgsl`).

use super::reads::Reads;
use super::RowKernel;
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/layer_norm.wgsl");
const SUBGROUP_SHADER: &str = include_str!("../../shaders/layer_norm_subgroup.wgsl");
const ROWS4_SHADER: &str = include_str!("../../shaders/layer_norm_rows4.wgsl");

/// Most vec4 an invocation of the held-row kernel keeps: 1 KiB of f32, dim 2048 at
/// lavapipe's 8 lanes.
const MAX_HELD: usize = 64;

/// Rows per subgroup of the held-row kernel, which reads gamma and beta once for them.
const HELD_ROWS: u32 = 8;

/// How the subgroup kernel reads its rows.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rows {
    /// One element at a time, on each of the three passes.
    Single,
    /// Four at a time with these reads, the row held in this many vec4 per invocation.
    Held(Reads, u32),
}

impl Rows {
    /// Held where `reads` are four at a time and a row fits in [`MAX_HELD`] vec4 per
    /// invocation at the adapter's least subgroup size.
    fn pick(pb: &PlanBuilder, reads: Reads, dim: usize) -> Rows {
        let lanes = (pb.ctx().info.subgroup_min_size as usize).max(1);
        let held = (dim / 4).div_ceil(lanes);
        match reads {
            Reads::Single => Rows::Single,
            _ if held > MAX_HELD => Rows::Single,
            r => Rows::Held(r, held as u32),
        }
    }
}

fn source(
    kernel: RowKernel,
    rows: Rows,
    gated: bool,
    t: DType,
    tw: DType,
    ty: DType,
) -> ShaderSource {
    let src = match (kernel, rows) {
        (RowKernel::Subgroup, Rows::Held(reads, held)) => {
            let part = reads.part().expect("held rows are read four at a time");
            ShaderSource::new("layer_norm", "main_rows4", &[part, ROWS4_SHADER])
                .u32("CACHE", held)
                .u32("ROWS", HELD_ROWS)
        }
        (RowKernel::Subgroup, Rows::Single) => ShaderSource::new(
            "layer_norm",
            "main_sg",
            &[super::reduce_shader(), SHADER, SUBGROUP_SHADER],
        ),
        _ => ShaderSource::new("layer_norm", "main", &[super::reduce_shader(), SHADER]),
    };
    src.alias("T", t.wgsl())
        .alias("TW", tw.wgsl())
        .alias("TY", ty.wgsl())
        .bool("GATED", gated)
}

/// Every variant [`layer_norm`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut v = Vec::new();
    for t in ts {
        let mut ways = vec![
            (RowKernel::Workgroup, Rows::Single),
            (RowKernel::Subgroup, Rows::Single),
        ];
        for &r in &Reads::choices(t)[1..] {
            ways.push((RowKernel::Subgroup, Rows::Held(r, 24)));
        }
        for (kernel, rows) in ways {
            for w in ts {
                for y in ts {
                    for gated in [false, true] {
                        v.push(source(kernel, rows, gated, t, w, y));
                    }
                }
            }
        }
    }
    v
}

/// Records `y = (x - mean) / sqrt(var + eps) * gamma + beta` per row.
pub fn layer_norm(
    pb: &mut PlanBuilder,
    x: TensorId,
    gamma: TensorId,
    beta: TensorId,
    eps: f32,
    out: Option<DType>,
) -> Result<TensorId> {
    layer_norm_with(pb, x, gamma, beta, eps, out, RowKernel::Auto)
}

/// [`layer_norm`] on `kernel` (`Subgroup` without subgroups is an error).
pub fn layer_norm_with(
    pb: &mut PlanBuilder,
    x: TensorId,
    gamma: TensorId,
    beta: TensorId,
    eps: f32,
    out: Option<DType>,
    kernel: RowKernel,
) -> Result<TensorId> {
    record(pb, x, None, (gamma, beta), eps, out, (kernel, None))
}

/// [`layer_norm`] of `silu(x) * gate` on `kernel`; `gate` of `x`'s shape and dtype.
pub fn swiglu_layer_norm(
    pb: &mut PlanBuilder,
    x: TensorId,
    gate: TensorId,
    (gamma, beta): (TensorId, TensorId),
    eps: f32,
    out: Option<DType>,
    kernel: RowKernel,
) -> Result<TensorId> {
    if pb.shape(gate) != pb.shape(x) || pb.dtype(gate) != pb.dtype(x) {
        return Err(shape_err(
            "layer_norm",
            format!(
                "gate {:?} {:?} must be x's {:?} {:?}",
                pb.shape(gate),
                pb.dtype(gate),
                pb.shape(x),
                pb.dtype(x)
            ),
        ));
    }
    record(pb, x, Some(gate), (gamma, beta), eps, out, (kernel, None))
}

/// The norm on `kernel`, whose subgroup form reads with `reads` (`None`: [`Reads::pick`]'s).
fn record(
    pb: &mut PlanBuilder,
    x: TensorId,
    gate: Option<TensorId>,
    (gamma, beta): (TensorId, TensorId),
    eps: f32,
    out: Option<DType>,
    (kernel, reads): (RowKernel, Option<Reads>),
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let dim = *sx
        .last()
        .ok_or_else(|| shape_err("layer_norm", "x is a scalar"))?;
    super::check_affine(pb, "layer_norm", gamma, beta, dim, &sx)?;
    let rows = sx.iter().product::<usize>() / dim.max(1);
    let label = match gate {
        Some(g) => format!("layer_norm(swiglu({}, {}))", pb.short(x), pb.short(g)),
        None => format!("layer_norm({})", pb.short(x)),
    };
    let ty = out.unwrap_or(pb.dtype(x));
    let y = pb.temp(&label, &sx, ty);
    let params = Bind::Params(vec![rows as u32, dim as u32, eps.to_bits()]);
    let binds = vec![
        params,
        Bind::Read(x),
        Bind::Read(gamma),
        Bind::Read(beta),
        Bind::Write(y),
        gate.map_or(Bind::Unused, Bind::Read),
    ];
    let kernel = kernel.resolve(pb.ctx(), "layer_norm")?;
    let streamed = [Some(x), gate, Some(y), Some(gamma), Some(beta)];
    let streamed: Vec<TensorId> = streamed.into_iter().flatten().collect();
    let reads = reads.unwrap_or_else(|| Reads::pick(pb, pb.dtype(x), dim, &streamed));
    let rows_read = match kernel {
        RowKernel::Subgroup => Rows::pick(pb, reads, dim),
        _ => Rows::Single,
    };
    let src = source(
        kernel,
        rows_read,
        gate.is_some(),
        pb.dtype(x),
        pb.dtype(gamma),
        ty,
    );
    let groups = match rows_read {
        Rows::Held(..) => kernel.groups(pb.ctx(), rows.div_ceil(HELD_ROWS as usize)),
        Rows::Single => kernel.groups(pb.ctx(), rows),
    };
    pb.dispatch(&label, src, binds, groups)?;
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
        check_types(shape, eps, DType::F16, DType::F16, rng)
    }

    /// x of dtype `tx` (values f16-exact where f16), output `ty`, against the reference,
    /// on every kernel and every way it reads.
    fn check_types(shape: &[usize], eps: f32, tx: DType, ty: DType, rng: &mut Rng) {
        for way in ways(tx, *shape.last().unwrap()) {
            check_kernel(shape, eps, tx, ty, way, rng);
        }
    }

    /// Every kernel with every read it takes at this dtype and dim: the workgroup kernel
    /// reads singly; the subgroup one singly, and four at a time where dim allows.
    fn ways(t: DType, dim: usize) -> Vec<(RowKernel, Option<Reads>)> {
        let mut v = Vec::new();
        for k in RowKernel::available(gpu()) {
            match k {
                RowKernel::Subgroup if dim.is_multiple_of(4) => {
                    v.extend(Reads::choices(t).iter().map(|&r| (k, Some(r))))
                }
                RowKernel::Subgroup => v.push((k, Some(Reads::Single))),
                _ => v.push((k, None)),
            }
        }
        v
    }

    fn check_kernel(
        shape: &[usize],
        eps: f32,
        tx: DType,
        ty: DType,
        way: (RowKernel, Option<Reads>),
        rng: &mut Rng,
    ) {
        let dim = *shape.last().unwrap();
        // An offset mean checks that the variance is taken about the mean.
        let mut x = rng.tensor(shape, 2.0, tx);
        let offset = x.data.iter().map(|v| v + 3.0).collect::<Vec<_>>();
        x.data = tx.round(&offset);
        let (g, b) = (
            rng.tensor(&[dim], 1.0, DType::F16),
            rng.tensor(&[dim], 1.0, DType::F16),
        );
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", shape, tx);
        let (gi, bi) = (
            pb.constant("g", &g, DType::F16),
            pb.constant("b", &b, DType::F16),
        );
        let y = record(&mut pb, xi, None, (gi, bi), eps, Some(ty), way).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        let what = format!("layer_norm {way:?} {shape:?} {tx:?} -> {ty:?}");
        let want = layer_norm_ref(&x, &g, &b, eps);
        if ty == DType::F16 {
            // f16 output rounding of O(3) values; f32 statistics.
            assert_close(&what, &got, &want, 2e-3, 2e-2);
        } else {
            // f32 output: statistics in another summation order over dim <= 768 values.
            assert_close(&what, &got, &want, 1e-5, 1e-4);
        }
    }

    #[test]
    fn f32_streams_normalise_into_f16_and_f32() {
        // The backbones' f32 residual stream into f16 GEMM input, and f32 throughout.
        let mut rng = Rng::new(seed());
        for (tx, ty) in [
            (DType::F32, DType::F16),
            (DType::F32, DType::F32),
            (DType::F16, DType::F32),
        ] {
            check_types(&[3, 7, 37], 1e-5, tx, ty, &mut rng);
            check_types(&[1025, 768], 1e-6, tx, ty, &mut rng);
        }
    }

    #[test]
    fn matches_reference_on_odd_and_real_shapes() {
        let mut rng = Rng::new(seed());
        check(&[3, 7, 37], 1e-5, &mut rng);
        check(&[5, 300], 1e-6, &mut rng);
        check(&[1, 5], 1e-5, &mut rng); // fewer elements than a subgroup has lanes
        check(&[9, 8], 1e-5, &mut rng); // rows past a workgroup's subgroups
        check(&[1025, 768], 1e-6, &mut rng); // EVA02 block norms
        check(&[5376, 256], 1e-5, &mut rng); // pixel decoder
    }

    #[test]
    fn gated_norm_matches_swiglu_then_norm() {
        // EVA02's ffn_ln on w1 and w2 outputs: 1025 tokens x 2048, f16 and f32 (the
        // branches' f32 precision); and an odd shape, on every kernel.
        use crate::ops::elementwise::Binary;
        let mut rng = Rng::new(seed());
        for (shape, t) in [
            (&[3usize, 7, 37][..], DType::F16),
            (&[1025, 2048], DType::F16),
            (&[1025, 2048], DType::F32),
        ] {
            let dim = *shape.last().unwrap();
            for way in ways(t, dim) {
                let (x, gate) = (rng.tensor(shape, 2.0, t), rng.tensor(shape, 2.0, t));
                let (g, b) = (
                    rng.tensor(&[dim], 1.0, DType::F16),
                    rng.tensor(&[dim], 1.0, DType::F16),
                );
                let mut pb = PlanBuilder::new(gpu());
                let (xi, gi) = (pb.input("x", shape, t), pb.input("gate", shape, t));
                let gb = (
                    pb.constant("g", &g, DType::F16),
                    pb.constant("b", &b, DType::F16),
                );
                let y = record(&mut pb, xi, Some(gi), gb, 1e-6, Some(DType::F16), way).unwrap();
                pb.keep(y);
                let plan = pb.finish().unwrap();
                let got = run_plan(&plan, &[(xi, &x), (gi, &gate)], y);
                let swiglu: Vec<f32> = x
                    .data
                    .iter()
                    .zip(&gate.data)
                    .map(|(&a, &b)| Binary::SwiGlu.apply(a, b))
                    .collect();
                let want = layer_norm_ref(&HostTensor::new(shape, swiglu), &g, &b, 1e-6);
                // As the plain norm into f16: f16 output rounding of O(3) values; the
                // product is f32 on both sides (exp's last bits aside).
                let what = format!("swiglu_layer_norm {way:?} {shape:?} {t:?}");
                assert_close(&what, &got, &want, 2e-3, 2e-2);
            }
        }
    }

    #[test]
    fn wrong_gamma_is_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[4, 8], DType::F16);
        let g = pb.input("g", &[7], DType::F16);
        let e = layer_norm(&mut pb, x, g, g, 1e-5, None)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("layer_norm:") && e.contains("[7]") && e.contains("[4, 8]"),
            "{e}"
        );
    }
}
