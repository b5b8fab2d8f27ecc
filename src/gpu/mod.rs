//! The GPU side: device, tensors, memory planning, pipelines, plans and timing.
//! Nothing here knows about the network; `ops` records kernels into plans.

pub mod arena;
pub mod context;
pub mod coop;
pub mod pack;
pub mod pipeline;
pub mod plan;
pub mod shader;
pub mod tensor;
pub mod timing;

pub use context::GpuContext;
pub use plan::{op_of, stage_of, Bind, Plan, PlanBuilder, TensorId};
pub use shader::ShaderSource;
pub use tensor::GpuTensor;

/// Threads per workgroup of the one-dimensional kernels (elementwise, resize, ...).
pub const WG_1D: u32 = 256;

/// A workgroup grid covering `groups` workgroups: wraps into y when x would pass the
/// adapter's per-dimension limit. Shaders recover the index with `flat_group` (common.wgsl).
pub fn grid_1d(ctx: &GpuContext, groups: u32) -> [u32; 3] {
    let max = ctx.limits.max_compute_workgroups_per_dimension.max(1);
    let groups = groups.max(1);
    if groups <= max {
        [groups, 1, 1]
    } else {
        [max, groups.div_ceil(max), 1]
    }
}
