//! A built plan ([`Plan`]): its dispatches ([`Step`]) encoded into one compute pass per
//! run, its inputs written and its kept tensors read back, and per-dispatch profiles.

use std::sync::Arc;

use super::{stage_of, Desc, Kind, TensorId};
use crate::error::{Error, Result};
use crate::gpu::arena::Assignment;
use crate::gpu::context::GpuContext;
use crate::gpu::pipeline::Pipeline;
use crate::gpu::tensor::{padded_bytes, GpuTensor};
use crate::gpu::timing::Timer;
use crate::tensor::HostTensor;

/// One recorded dispatch.
pub(crate) struct Step {
    pub label: String,
    /// Whether the kernel runs on cooperative matrices.
    pub coop: bool,
    /// Credited by [`PlanBuilder::count_flops`].
    pub flops: u64,
    pub(super) pipeline: Arc<Pipeline>,
    pub(super) bind_group: wgpu::BindGroup,
    pub(super) groups: [u32; 3],
}

impl Step {
    pub(crate) fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.groups[0], self.groups[1], self.groups[2]);
    }
}

/// A built plan: run it as often as needed; nothing is allocated per run.
pub struct Plan {
    pub(super) descs: Vec<Desc>,
    pub(super) tensors: Vec<Option<GpuTensor>>,
    pub(super) steps: Vec<Step>,
    pub(super) arena: Assignment,
    pub(super) slots: Vec<Arc<wgpu::Buffer>>,
    pub(super) timer: Option<Timer>,
}

impl Plan {
    /// The GPU tensor behind `id`, for binding it elsewhere.
    pub fn tensor(&self, id: TensorId) -> Result<&GpuTensor> {
        self.tensors[id.0].as_ref().ok_or_else(|| {
            Error::Plan(format!(
                "`{}` is never used, so it has no buffer",
                self.descs[id.0].label
            ))
        })
    }

    /// Writes an input for the next run (an input itself, not a view of one: a view's
    /// last 4-byte word may hold its root's next element).
    pub fn write(&self, ctx: &GpuContext, id: TensorId, values: &[f32]) -> Result<()> {
        let d = &self.descs[id.0];
        if d.kind != Kind::Input || d.view_of.is_some() {
            return Err(Error::Plan(format!(
                "`{}` is not an input of the plan",
                d.label
            )));
        }
        self.tensor(id)?.write(ctx, values)
    }

    /// Reads an input, a constant or a kept tensor after a run.
    pub fn read(&self, ctx: &GpuContext, id: TensorId) -> Result<HostTensor> {
        let d = &self.descs[id.0];
        let root_kept = d.view_of.is_some_and(|r| self.descs[r].keep);
        if d.kind == Kind::Temp && !d.keep && !root_kept {
            return Err(Error::Plan(format!(
                "`{}` was not kept, so its memory may hold another tensor",
                d.label
            )));
        }
        self.tensor(id)?.download(ctx)
    }

    /// Fills every arena buffer with 0xFF bytes (NaN in f16 and f32), so a kernel that
    /// leaves an output element unwritten shows up as NaN.
    pub fn poison(&self, ctx: &GpuContext) {
        for s in &self.slots {
            ctx.queue.write_buffer(s, 0, &vec![0xFF; s.size() as usize]);
        }
    }

    /// Encodes every dispatch into one compute pass and submits once. Does not wait.
    pub fn run(&self, ctx: &GpuContext) -> Result<()> {
        ctx.checked("running the plan", || {
            ctx.queue.submit([self.encode(ctx)]);
        })
    }

    /// Encodes every dispatch as [`Plan::run`] does and drops the commands unsubmitted:
    /// the host's encoding cost of a frame, for benchmarks.
    pub fn encode_only(&self, ctx: &GpuContext) -> Result<()> {
        ctx.checked("encoding the plan", || drop(self.encode(ctx)))
    }

    /// Every dispatch in one compute pass, as one command buffer.
    fn encode(&self, ctx: &GpuContext) -> wgpu::CommandBuffer {
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = enc.begin_compute_pass(&Default::default());
            for s in &self.steps {
                s.encode(&mut pass);
            }
        }
        enc.finish()
    }

    /// Runs once with a timestamp around every dispatch and returns (label, milliseconds)
    /// per dispatch. Fails when the adapter has no timestamp queries.
    pub fn run_profiled(&self, ctx: &GpuContext) -> Result<Vec<(String, f64)>> {
        let timer = self.timer.as_ref().ok_or_else(|| {
            Error::Plan("the adapter has no TIMESTAMP_QUERY; cannot profile".into())
        })?;
        let ms = timer.run(ctx, &self.steps)?;
        Ok(self.steps.iter().map(|s| s.label.clone()).zip(ms).collect())
    }

    /// [`Plan::run_profiled`] summed per stage ([`stage_of`] each label), in the order the
    /// stages first run.
    pub fn run_profiled_stages(&self, ctx: &GpuContext) -> Result<Vec<(String, f64)>> {
        let mut stages: Vec<(String, f64)> = Vec::new();
        for (label, ms) in self.run_profiled(ctx)? {
            let stage = stage_of(&label);
            match stages.iter_mut().find(|(s, _)| s == stage) {
                Some((_, sum)) => *sum += ms,
                None => stages.push((stage.to_string(), ms)),
            }
        }
        Ok(stages)
    }

    /// Each dispatch's label and whether it took the cooperative-matrix path, in run
    /// order (the order of [`Plan::run_profiled`]'s times).
    pub fn paths(&self) -> impl Iterator<Item = (&str, bool)> {
        self.steps.iter().map(|s| (s.label.as_str(), s.coop))
    }

    /// Each dispatch's label and FLOPs (2 per multiply-add of the matrix products,
    /// convolutions and attention; 0 for every other op), in run order.
    pub fn dispatch_flops(&self) -> impl Iterator<Item = (&str, u64)> {
        self.steps.iter().map(|s| (s.label.as_str(), s.flops))
    }

    /// FLOPs of one run: the sum of [`Plan::dispatch_flops`].
    pub fn flops(&self) -> u64 {
        self.steps.iter().map(|s| s.flops).sum()
    }

    /// Number of dispatches per run.
    pub fn dispatches(&self) -> usize {
        self.steps.len()
    }

    /// Bytes of the arena's buffers (intermediates only).
    pub fn arena_bytes(&self) -> u64 {
        self.arena.total_bytes()
    }

    /// Each input's and intermediate's label and bytes, in recording order.
    pub fn tensor_bytes(&self) -> impl Iterator<Item = (&str, u64)> {
        self.descs
            .iter()
            .filter(|d| d.kind != Kind::Constant && d.view_of.is_none())
            .map(|d| (d.label.as_str(), padded_bytes(&d.shape, d.dtype)))
    }

    /// Bytes of every buffer the plan holds: arena, inputs and constants.
    pub fn total_bytes(&self) -> u64 {
        let own: u64 = self
            .descs
            .iter()
            .filter(|d| d.kind != Kind::Temp && d.view_of.is_none())
            .map(|d| padded_bytes(&d.shape, d.dtype))
            .sum();
        own + self.arena_bytes()
    }
}
