//! Layer normalisation over the last axis.
//! - `x`: [..., dim], f16 or f32. `gamma`, `beta`: \[dim]. Output: `x`'s shape, f16 or
//!   f32 (`out`, default `x`'s dtype).
//! - Statistics in f32; eps from the config (EVA02 uses 1e-6, PyTorch's default 1e-5).
//! - [`swiglu_layer_norm`] normalises `silu(x) * gate` (x and gate of one shape and
//!   dtype), computed as the rows are read: EVA02's MLP norm without its input in memory.
//! - Two kernels ([`RowKernel`]): `Workgroup` (`shaders/layer_norm.wgsl`, the fallback)
//!   and `Subgroup` (`shaders/layer_norm_subgroup.wgsl`), which `Auto` picks where the
//!   adapter has subgroups. `Subgroup`'s output pass reads and writes four elements at a
//!   time ([`Reads`], `shaders/layer_norm_vec4.wgsl`) where dim is a multiple of 4 and
//!   the tensors start 16-byte aligned, with the same statistics and outputs.
//! - [`swiglu_layer_norm`] on `Subgroup` holds each row in workgroup memory where a
//!   workgroup's rows fit (`hold`, `shaders/layer_norm_held.wgsl`): x and the gate are
//!   read and silu computed once, not three times, with the same output bits.

use super::reads::Reads;
use super::{RowKernel, SUBGROUP_ROWS_WG};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, GpuContext, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/layer_norm.wgsl");
const SUBGROUP_SHADER: &str = include_str!("../../shaders/layer_norm_subgroup.wgsl");
const VEC4_SHADER: &str = include_str!("../../shaders/layer_norm_vec4.wgsl");
const HELD_SHADER: &str = include_str!("../../shaders/layer_norm_held.wgsl");

/// How the subgroup kernel takes its rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Take {
    /// From memory in every pass, the output pass with these reads.
    Read(Reads),
    /// Read once and held in workgroup memory, y written one at a time.
    Held(Hold),
}

/// The held kernel's geometry: invocations per workgroup, and the f32 it holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Hold {
    wg: u32,
    len: u32,
}

/// The held kernel for rows of `dim` here, where they fit: the largest workgroup, from
/// [`SUBGROUP_ROWS_WG`] down to the largest subgroup size, whose rows (one per subgroup at
/// the smallest size) fit in workgroup memory. On lavapipe (8-wide subgroups, 32 KiB)
/// that is 64 invocations up to dim 1024 and 32 for EVA02's 2048.
fn hold(ctx: &GpuContext, dim: usize) -> Option<Hold> {
    let (min, max) = (ctx.info.subgroup_min_size, ctx.info.subgroup_max_size);
    if !ctx.has_subgroups() || !min.is_power_of_two() || min > max || max > SUBGROUP_ROWS_WG {
        return None;
    }
    let limit = ctx.limits.max_compute_workgroup_storage_size as usize;
    let mut wg = SUBGROUP_ROWS_WG;
    while wg >= max {
        let len = (wg / min) as usize * dim;
        if len * 4 <= limit {
            return Some(Hold {
                wg,
                len: len as u32,
            });
        }
        wg /= 2;
    }
    None
}

/// `take`: how `Subgroup` takes x and the gate (the workgroup kernel reads one at a time).
fn source(
    kernel: RowKernel,
    gated: bool,
    (t, tw, ty): (DType, DType, DType),
    take: Take,
) -> ShaderSource {
    let reduce = super::reduce_shader();
    let src = match (kernel, take) {
        (RowKernel::Subgroup, Take::Held(h)) => {
            ShaderSource::new("layer_norm", "main_held", &[reduce, SHADER, HELD_SHADER])
                .u32("WG", h.wg)
                .u32("HELD", h.len)
        }
        (RowKernel::Subgroup, Take::Read(r)) => match r.part() {
            Some(part) => ShaderSource::new(
                "layer_norm",
                "main_sg4",
                &[reduce, SHADER, SUBGROUP_SHADER, part, VEC4_SHADER],
            ),
            None => ShaderSource::new("layer_norm", "main_sg", &[reduce, SHADER, SUBGROUP_SHADER]),
        },
        _ => ShaderSource::new("layer_norm", "main", &[reduce, SHADER]),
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
        let held = Take::Held(Hold {
            wg: 64,
            len: 8 * 256,
        });
        let kernels = Reads::choices(t)
            .iter()
            .map(|&r| (RowKernel::Subgroup, Take::Read(r)))
            .chain([(RowKernel::Subgroup, held)])
            .chain([(RowKernel::Workgroup, Take::Read(Reads::Single))]);
        for (kernel, take) in kernels {
            for w in ts {
                for y in ts {
                    for gated in [false, true] {
                        v.push(source(kernel, gated, (t, w, y), take));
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

fn record(
    pb: &mut PlanBuilder,
    x: TensorId,
    gate: Option<TensorId>,
    (gamma, beta): (TensorId, TensorId),
    eps: f32,
    out: Option<DType>,
    (kernel, take): (RowKernel, Option<Take>),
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
    let gate_bind = gate.map_or(Bind::Unused, Bind::Read);
    let mut binds = vec![
        params,
        Bind::Read(x),
        Bind::Read(gamma),
        Bind::Read(beta),
        Bind::Write(y),
        gate_bind.clone(),
    ];
    let kernel = kernel.resolve(pb.ctx(), "layer_norm")?;
    let t = pb.dtype(x);
    // The gated norm holds its rows where they fit, as each pass would compute silu
    // again: at 1025x2048 it went from 56.6 to 49.6 ms on Mesa 22.3's lavapipe and from
    // 10.5 to 10.1-10.4 on Mesa 26's (f32 in: 63.4 to 49.8, 10.7 to 10.1). The plain norm
    // reads its rows again, which was faster on both: held, 5376x256 went from 23.0 to
    // 26.7 ms and from 5.5-6.0 to 6.2-6.5 (`cargo bench --bench kernels -- layer_norm`).
    let take = match kernel {
        RowKernel::Subgroup => take
            .or_else(|| {
                hold(pb.ctx(), dim)
                    .filter(|_| gate.is_some())
                    .map(Take::Held)
            })
            .unwrap_or_else(|| {
                let streamed: Vec<TensorId> = [x, y].into_iter().chain(gate).collect();
                Take::Read(Reads::pick(pb, t, dim, &streamed))
            }),
        _ => Take::Read(Reads::Single),
    };
    let groups = match take {
        Take::Held(h) => super::subgroup_rows_grid(pb.ctx(), rows, h.wg),
        Take::Read(_) => kernel.groups(pb.ctx(), rows),
    };
    if matches!(take, Take::Read(r) if r != Reads::Single) {
        // x, the gate and y again, as the output pass reads and writes them four at a time.
        binds.extend([Bind::Read(x), gate_bind, Bind::Write(y)]);
    }
    let src = source(kernel, gate.is_some(), (t, pb.dtype(gamma), ty), take);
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
    use crate::testing::{assert_close, assert_same_bits, gpu, run_plan, seed, Rng};

    fn check(shape: &[usize], eps: f32, rng: &mut Rng) {
        check_types(shape, eps, DType::F16, DType::F16, rng)
    }

    /// Every kernel with the way it takes its rows picked itself (`None`: held rows for
    /// the gated norm where they fit, as on lavapipe at every width here), and where rows
    /// of `dim` can be read four at a time, `Subgroup` reading them with each of
    /// [`Reads::choices`] forced.
    fn kernels(dim: usize, t: DType) -> Vec<(RowKernel, Option<Take>)> {
        let mut v: Vec<_> = RowKernel::available(gpu())
            .into_iter()
            .map(|k| (k, None))
            .collect();
        if gpu().has_subgroups() && dim.is_multiple_of(4) {
            v.extend(
                Reads::choices(t)
                    .iter()
                    .map(|&r| (RowKernel::Subgroup, Some(Take::Read(r)))),
            );
        }
        v
    }

    /// x of dtype `tx` (values f16-exact where f16), output `ty`, against the reference,
    /// on every kernel and read.
    fn check_types(shape: &[usize], eps: f32, tx: DType, ty: DType, rng: &mut Rng) {
        for k in kernels(*shape.last().unwrap(), tx) {
            check_kernel(shape, eps, tx, ty, k, rng);
        }
    }

    fn check_kernel(
        shape: &[usize],
        eps: f32,
        tx: DType,
        ty: DType,
        k: (RowKernel, Option<Take>),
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
        let y = record(&mut pb, xi, None, (gi, bi), eps, Some(ty), k).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        let what = format!("layer_norm {k:?} {shape:?} {tx:?} -> {ty:?}");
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
            for k in kernels(dim, t) {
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
                let y = record(&mut pb, xi, Some(gi), gb, 1e-6, Some(DType::F16), k).unwrap();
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
                let what = format!("swiglu_layer_norm {k:?} {shape:?} {t:?}");
                assert_close(&what, &got, &want, 2e-3, 2e-2);
            }
        }
    }

    #[test]
    fn held_rows_and_the_output_pass_four_at_a_time_give_the_same_bits() {
        // Subgroup's statistics are the same values in the same order either way, so the
        // held rows and every read of the output pass must give exactly the outputs of
        // one at a time: the norm at the pixel decoder's and EVA02's widths and a tiny
        // one, and the gated norm at EVA02's MLP width, into f16 and f32.
        if !gpu().has_subgroups() {
            eprintln!("skipped: the subgroup kernel needs subgroups, which this adapter lacks");
            return;
        }
        let mut rng = Rng::new(seed());
        for (shape, t, gated) in [
            (&[9usize, 8][..], DType::F16, false),
            (&[5376, 256], DType::F16, false),
            (&[1025, 768], DType::F32, false),
            (&[1025, 2048], DType::F16, true),
            (&[1025, 2048], DType::F32, true),
        ] {
            let dim = *shape.last().unwrap();
            let (x, gate) = (rng.tensor(shape, 2.0, t), rng.tensor(shape, 2.0, t));
            let (g, b) = (
                rng.tensor(&[dim], 1.0, DType::F16),
                rng.tensor(&[dim], 1.0, DType::F16),
            );
            for ty in [DType::F16, DType::F32] {
                let run = |take| {
                    let mut pb = PlanBuilder::new(gpu());
                    let (xi, gi) = (pb.input("x", shape, t), pb.input("gate", shape, t));
                    let wb = (
                        pb.constant("g", &g, DType::F16),
                        pb.constant("b", &b, DType::F16),
                    );
                    let k = (RowKernel::Subgroup, Some(take));
                    let gate_in = gated.then_some(gi);
                    let y = record(&mut pb, xi, gate_in, wb, 1e-6, Some(ty), k).unwrap();
                    pb.keep(y);
                    let plan = pb.finish().unwrap();
                    let inputs = [(xi, &x), (gi, &gate)];
                    run_plan(&plan, &inputs[..1 + gated as usize], y)
                };
                let one = run(Take::Read(Reads::Single));
                let reads = Reads::choices(t)[1..].iter().map(|&r| Take::Read(r));
                for take in reads.chain(hold(gpu(), dim).map(Take::Held)) {
                    let got = run(take);
                    let what = format!("{shape:?} {t:?} -> {ty:?} gated {gated} {take:?}");
                    assert_same_bits(&format!("{what}, against one at a time"), &got, &one);
                }
            }
        }
    }

    #[test]
    fn held_rows_fit_the_workgroup_memory_they_take() {
        // Every subgroup of the workgroup, at the smallest subgroup size, has a row of
        // its own in what the kernel declares, and that fits; rows too wide for one
        // subgroup's row take the other kernels.
        let ctx = gpu();
        let limit = ctx.limits.max_compute_workgroup_storage_size as usize;
        for dim in [8, 256, 768, 2048] {
            let Some(h) = hold(ctx, dim) else { continue };
            let subgroups = (h.wg / ctx.info.subgroup_min_size) as usize;
            assert!(
                h.wg.is_multiple_of(ctx.info.subgroup_max_size),
                "{dim}: {h:?}"
            );
            assert!(h.len as usize >= subgroups * dim, "{dim}: {h:?}");
            assert!(4 * h.len as usize <= limit, "{dim}: {h:?}, {limit} B");
        }
        assert_eq!(hold(ctx, limit), None);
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
