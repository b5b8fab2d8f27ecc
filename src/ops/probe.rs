//! The GEMM probe: the adapter's rate on the core and operand types the frame's largest
//! GEMMs take, measured beside a frame so that the frame's effective rate has a
//! roofline from the same run.

use super::gemm::Variant;
use super::matmul::{matmul, Matmul};
use crate::error::Result;
use crate::gpu::timing::{measure, Clock};
use crate::gpu::{GpuContext, PlanBuilder};
use crate::model::precision::Precision;
use crate::rng::Rng;
use crate::tensor::DType;

/// The shape the probe runs: the backbones' MLP GEMM at real size (tokens, K, N), the
/// frame's largest and most frequent one.
pub const SHAPE: (usize, usize, usize) = (1025, 768, 2048);

/// What the probe measured.
#[derive(Clone, Debug)]
pub struct Probe {
    /// GFLOPS of the median run.
    pub gflops: f64,
    pub median_ms: f64,
    pub clock: Clock,
    /// The core and operand types, as `tiled, F32 x F16`.
    pub path: String,
}

/// Runs `a [M, K] @ w [N, K]^T` of [`SHAPE`] (f16 weights; activations f32 where the
/// default [`Precision`] gives GEMMs f32 inputs, else f16) once untimed and `iters`
/// times timed, on the core the frame's GEMMs pick ([`Variant::for_operands`]).
pub fn gemm(ctx: &GpuContext, iters: usize) -> Result<Probe> {
    let (m, k, n) = SHAPE;
    let a_type = match Precision::for_context(ctx).gemm_in {
        true => DType::F32,
        false => DType::F16,
    };
    let variant = Variant::for_operands(ctx, a_type, DType::F16);
    let mut pb = PlanBuilder::new(ctx);
    let a = pb.input("probe.a", &[m, k], a_type);
    let w = Rng::new(1).tensor(&[n, k], 0.05, DType::F16);
    let w = pb.constant("probe.w", &w, DType::F16);
    let opt = Matmul {
        trans_b: true,
        variant,
        ..Default::default()
    };
    let out = matmul(&mut pb, a, w, &opt)?;
    pb.keep(out);
    let plan = pb.finish()?;
    let t = measure(ctx, &plan, 1, iters)?;
    Ok(Probe {
        gflops: plan.flops() as f64 / (t.median_ms / 1e3) / 1e9,
        median_ms: t.median_ms,
        clock: t.clock,
        path: format!("{}, {a_type:?} x F16", variant.name()),
    })
}
