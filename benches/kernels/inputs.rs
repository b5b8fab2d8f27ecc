//! The inputs the kernel benchmark's cases record: activations, weights and the
//! Linear-layout matmul options.

use otdrive::gpu::{PlanBuilder, TensorId};
use otdrive::ops::gemm::Variant;
use otdrive::ops::matmul::Matmul;
use otdrive::testing::Rng;
use otdrive::DType::{self, F16};

pub(crate) fn input(pb: &mut PlanBuilder, shape: &[usize]) -> TensorId {
    pb.input("x", shape, F16)
}

/// An f32 activation, as the backbones' residual streams and branches are.
pub(crate) fn stream(pb: &mut PlanBuilder, shape: &[usize]) -> TensorId {
    pb.input("x", shape, DType::F32)
}

pub(crate) fn weight(pb: &mut PlanBuilder, rng: &mut Rng, shape: &[usize]) -> TensorId {
    let t = rng.tensor(shape, 0.05, F16);
    pb.constant("w", &t, F16)
}

pub(crate) fn mm(v: Variant) -> Matmul {
    Matmul {
        trans_b: true,
        variant: v,
        ..Default::default()
    }
}
