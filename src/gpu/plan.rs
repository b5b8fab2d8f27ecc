//! Plans: a static graph of dispatches, recorded once per model configuration and input
//! size. Building one makes every buffer, pipeline and bind group; running it only encodes
//! the dispatches into one compute pass and submits once.

use std::num::NonZeroU64;
use std::sync::Arc;

use super::arena::{self, Lifetime};
use super::context::GpuContext;
use super::pack::Packer;
use super::pipeline::BindKind;
use super::shader::ShaderSource;
use super::tensor::{padded_bytes, GpuTensor, TENSOR_USAGE};
use super::timing::Timer;
use crate::error::{Error, Result};
use crate::tensor::{DType, HostTensor};

// Views of a root's memory: `PlanBuilder::view`, `view_rows`, `row_planes`.
#[path = "plan_views.rs"]
mod views;
// The built plan: running, reading and profiling it.
#[path = "plan_run.rs"]
mod run;
pub use run::Plan;
pub(crate) use run::Step;

/// Names a tensor of a plan under construction, and of the plan built from it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TensorId(usize);

/// What one binding slot of a dispatch holds; slot i is `@binding(i)`.
#[derive(Clone, Debug)]
pub enum Bind {
    /// A tensor bound `var<storage, read>`.
    Read(TensorId),
    /// A tensor bound `var<storage, read_write>`; only the plan's own tensors can be written.
    Write(TensorId),
    /// A uniform block of 32-bit words (u32, or f32 by `to_bits`), padded to 16 bytes.
    Params(Vec<u32>),
    /// An optional input the variant does not read: nothing is bound
    /// ([`BindKind::Unused`]).
    Unused,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Kind {
    /// Written by the host before each run; lives for the whole plan.
    Input,
    /// Weights and tables uploaded once; never written by a dispatch.
    Constant,
    /// Written by a dispatch; memory comes from the arena.
    Temp,
}

struct Desc {
    label: String,
    shape: Vec<usize>,
    dtype: DType,
    kind: Kind,
    /// Kept to the end of the run so the host can read it.
    keep: bool,
    constant: Option<GpuTensor>,
    /// The tensor whose memory this one views under its own shape (never a view
    /// itself); `None` for a tensor with memory of its own.
    view_of: Option<usize>,
    /// Where a view starts in its root's memory, in bytes (0 for a whole-tensor view).
    view_offset: u64,
}

struct Pending {
    label: String,
    src: ShaderSource,
    binds: Vec<Bind>,
    groups: [u32; 3],
    flops: u64,
}

/// The stage of a dispatch label made under [`PlanBuilder::set_stage`] (`""` if none).
pub fn stage_of(label: &str) -> &str {
    label.split_once('/').map_or("", |(s, _)| s)
}

/// The op of a dispatch label, `matmul` of `backbone.rgb/matmul(x, w)`.
pub fn op_of(label: &str) -> &str {
    let op = label.split_once('/').map_or(label, |(_, op)| op);
    op.split_once('(').map_or(op, |(name, _)| name).trim()
}

/// Records tensors and dispatches; [`PlanBuilder::finish`] turns them into a [`Plan`].
pub struct PlanBuilder<'c> {
    ctx: &'c GpuContext,
    tensors: Vec<Desc>,
    pending: Vec<Pending>,
    stage: String,
    /// Where the plan's own constants go: shared buffers, few to bind.
    constants: Packer,
}

impl<'c> PlanBuilder<'c> {
    pub fn new(ctx: &'c GpuContext) -> Self {
        PlanBuilder {
            ctx,
            tensors: Vec::new(),
            pending: Vec::new(),
            stage: String::new(),
            constants: Packer::default(),
        }
    }

    /// Names the model stage of the dispatches recorded from now on: their labels read
    /// `stage/op`, which profiles group by ([`stage_of`]).
    pub fn set_stage(&mut self, stage: &str) {
        self.stage = stage.to_string();
    }

    /// The context the plan is built for (limits, features).
    pub fn ctx(&self) -> &'c GpuContext {
        self.ctx
    }

    fn add(
        &mut self,
        label: &str,
        shape: &[usize],
        dtype: DType,
        kind: Kind,
        constant: Option<GpuTensor>,
    ) -> TensorId {
        self.tensors.push(Desc {
            label: label.into(),
            shape: shape.to_vec(),
            dtype,
            kind,
            keep: false,
            constant,
            view_of: None,
            view_offset: 0,
        });
        TensorId(self.tensors.len() - 1)
    }

    /// The tensor with memory of its own behind `id` (`id` itself unless a view).
    fn root(&self, id: TensorId) -> usize {
        self.tensors[id.0].view_of.unwrap_or(id.0)
    }

    /// A tensor the host writes before each run (an image, a token batch).
    pub fn input(&mut self, label: &str, shape: &[usize], dtype: DType) -> TensorId {
        self.add(label, shape, dtype, Kind::Input, None)
    }

    /// A constant (weights, tables), uploaded now into the plan's shared constant buffers
    /// ([`Packer`]) and never written by a dispatch.
    pub fn constant(&mut self, label: &str, host: &HostTensor, dtype: DType) -> TensorId {
        let t = self.constants.upload(self.ctx, label, host, dtype);
        self.import(label, t)
    }

    /// An already uploaded tensor used as a constant (weights shared between plans).
    pub fn import(&mut self, label: &str, t: GpuTensor) -> TensorId {
        let (shape, dtype) = (t.shape.clone(), t.dtype);
        self.add(label, &shape, dtype, Kind::Constant, Some(t))
    }

    /// An intermediate written by a dispatch; its memory comes from the arena.
    pub fn temp(&mut self, label: &str, shape: &[usize], dtype: DType) -> TensorId {
        self.add(label, shape, dtype, Kind::Temp, None)
    }

    /// Keeps `id` alive to the end of the run, so the host can read it afterwards.
    pub fn keep(&mut self, id: TensorId) {
        self.tensors[id.0].keep = true;
    }

    /// Shape of a recorded tensor.
    pub fn shape(&self, id: TensorId) -> &[usize] {
        &self.tensors[id.0].shape
    }

    /// Element type of a recorded tensor.
    pub fn dtype(&self, id: TensorId) -> DType {
        self.tensors[id.0].dtype
    }

    /// Label of a recorded tensor.
    pub fn label(&self, id: TensorId) -> &str {
        &self.tensors[id.0].label
    }

    /// A bounded name for `id` in other tensors' labels: an input's or constant's own
    /// label, or `t<index>` for an op's output (op labels would otherwise nest without
    /// bound through a deep network).
    pub fn short(&self, id: TensorId) -> String {
        match self.tensors[id.0].kind {
            Kind::Temp => format!("t{}", id.0),
            _ => self.tensors[id.0].label.clone(),
        }
    }

    /// Number of dispatches recorded so far.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether no dispatch has been recorded.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Records a dispatch of `src` over `groups` workgroups.
    ///
    /// Fails if a tensor is both read and written (wgpu forbids one buffer bound read-only
    /// and read-write in one dispatch), if an input or constant is written, or if the grid
    /// exceeds the adapter's limit.
    pub fn dispatch(
        &mut self,
        label: &str,
        src: ShaderSource,
        binds: Vec<Bind>,
        groups: [u32; 3],
    ) -> Result<()> {
        let max = self.ctx.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) || groups.contains(&0) {
            return Err(Error::Plan(format!(
                "dispatch `{label}`: grid {groups:?} is empty or exceeds the adapter's {max} per dimension"
            )));
        }
        for b in &binds {
            let Bind::Write(w) = b else { continue };
            if self.tensors[w.0].kind != Kind::Temp {
                return Err(Error::Plan(format!(
                    "dispatch `{label}` writes `{}`, which is an input or constant",
                    self.tensors[w.0].label
                )));
            }
            if binds
                .iter()
                .any(|r| matches!(r, Bind::Read(x) if self.root(*x) == self.root(*w)))
            {
                return Err(Error::Plan(format!(
                    "dispatch `{label}` binds `{}` both read-only and read-write",
                    self.tensors[w.0].label
                )));
            }
        }
        let label = if self.stage.is_empty() {
            label.to_string()
        } else {
            format!("{}/{label}", self.stage)
        };
        self.pending.push(Pending {
            label,
            src,
            binds,
            groups,
            flops: 0,
        });
        Ok(())
    }

    /// Credits the dispatch recorded last with `flops` floating-point operations, 2 per
    /// multiply-add: what matrix products, convolutions and attention call after their
    /// dispatch, for [`Plan::flops`].
    pub fn count_flops(&mut self, flops: usize) {
        if let Some(p) = self.pending.last_mut() {
            p.flops += flops as u64;
        }
    }

    /// Drops the dispatches whose work nothing uses: those that write only tensors (by
    /// their root's memory) that are neither kept nor read by a dispatch that stays.
    /// Dead work is recorded where a model computes a value only for a dump the plan
    /// was not asked to keep (the decoder's intermediate class logits).
    fn prune(&mut self) {
        let mut live = vec![false; self.tensors.len()];
        for (i, d) in self.tensors.iter().enumerate() {
            live[d.view_of.unwrap_or(i)] |= d.keep;
        }
        let mut stays = vec![false; self.pending.len()];
        for (s, p) in self.pending.iter().enumerate().rev() {
            let mut written = p.binds.iter().filter_map(|b| match b {
                Bind::Write(t) => Some(self.root(*t)),
                _ => None,
            });
            if !written.any(|r| live[r]) {
                continue;
            }
            stays[s] = true;
            for b in &p.binds {
                if let Bind::Read(t) | Bind::Write(t) = b {
                    live[self.root(*t)] = true;
                }
            }
        }
        let mut stays = stays.into_iter();
        self.pending.retain(|_| stays.next() == Some(true));
    }

    /// Lifetimes of the temporaries, in dispatch indices; `None` for unused ones.
    fn lifetimes(&self) -> Result<Vec<Option<Lifetime>>> {
        let n = self.pending.len();
        let mut life: Vec<Option<Lifetime>> = vec![None; self.tensors.len()];
        for (i, p) in self.pending.iter().enumerate() {
            for b in &p.binds {
                let (id, writes) = match b {
                    Bind::Read(id) => (id, false),
                    Bind::Write(id) => (id, true),
                    _ => continue,
                };
                let root = self.root(*id);
                let d = &self.tensors[root];
                if d.kind != Kind::Temp {
                    continue;
                }
                match &mut life[root] {
                    Some(l) => l.last = i,
                    None if writes => {
                        life[root] = Some(Lifetime {
                            bytes: padded_bytes(&d.shape, d.dtype),
                            first: i,
                            last: i,
                        })
                    }
                    None => {
                        return Err(Error::Plan(format!(
                            "dispatch `{}` reads `{}` before any dispatch writes it",
                            p.label, d.label
                        )))
                    }
                }
            }
        }
        for (i, d) in self.tensors.iter().enumerate() {
            if d.keep && d.kind == Kind::Temp {
                let l = life[d.view_of.unwrap_or(i)].as_mut().ok_or_else(|| {
                    Error::Plan(format!("`{}` is kept but no dispatch writes it", d.label))
                })?;
                l.last = n;
            }
        }
        Ok(life)
    }

    /// Drops dead dispatches (`Self::prune`), allocates the arena, compiles the
    /// pipelines and creates every bind group.
    pub fn finish(mut self) -> Result<Plan> {
        // The graph as recorded is checked whole, dead dispatches included: a read before
        // any write is a bug of the caller wherever it is.
        self.lifetimes()?;
        self.prune();
        let ctx = self.ctx;
        // Inputs and intermediates are bound whole: none may exceed what the adapter binds.
        let limit = ctx.max_binding_bytes();
        if let Some(d) = self
            .tensors
            .iter()
            .filter(|d| d.kind != Kind::Constant)
            .find(|d| padded_bytes(&d.shape, d.dtype) > limit)
        {
            return Err(Error::Plan(format!(
                "`{}` {:?} {:?} needs {} bytes, over the {limit} bytes adapter `{}` binds at most",
                d.label,
                d.shape,
                d.dtype,
                padded_bytes(&d.shape, d.dtype),
                ctx.info.name
            )));
        }
        let life = self.lifetimes()?;
        let temps: Vec<usize> = (0..life.len()).filter(|&i| life[i].is_some()).collect();
        let arena = arena::assign(&temps.iter().map(|&i| life[i].unwrap()).collect::<Vec<_>>());
        let slots: Vec<Arc<wgpu::Buffer>> = arena
            .slot_bytes
            .iter()
            .enumerate()
            .map(|(s, &b)| Arc::new(ctx.create_buffer(&format!("arena slot {s}"), b, TENSOR_USAGE)))
            .collect();
        let mut tensors: Vec<Option<GpuTensor>> = vec![None; self.tensors.len()];
        for (k, &i) in temps.iter().enumerate() {
            let d = &self.tensors[i];
            tensors[i] = Some(GpuTensor {
                buffer: slots[arena.slot_of[k]].clone(),
                offset: 0,
                shape: d.shape.clone(),
                dtype: d.dtype,
            });
        }
        for (i, d) in self.tensors.iter().enumerate() {
            match d.kind {
                _ if d.view_of.is_some() => {}
                Kind::Input => {
                    tensors[i] = Some(GpuTensor::empty(ctx, &d.label, &d.shape, d.dtype))
                }
                Kind::Constant => tensors[i] = d.constant.clone(),
                Kind::Temp => {}
            }
        }
        for (i, d) in self.tensors.iter().enumerate() {
            if let Some(root) = d.view_of {
                tensors[i] = tensors[root].as_ref().map(|t| GpuTensor {
                    buffer: t.buffer.clone(),
                    offset: t.offset + d.view_offset,
                    shape: d.shape.clone(),
                    dtype: d.dtype,
                });
            }
        }
        let (params, params_at) = self.params_buffer();
        let mut steps = Vec::with_capacity(self.pending.len());
        for (p, at) in self.pending.iter().zip(&params_at) {
            steps.push(self.build_step(p, &tensors, params.as_ref().map(|b| (b, at)))?);
        }
        // The pipelines are compiled now; keep any new ones in the on-disk cache. Best
        // effort: a cache that cannot be written costs the next start time only.
        let _ = ctx.pipelines.save();
        let timer = ctx.has_timestamps().then(|| Timer::new(ctx, steps.len()));
        Ok(Plan {
            descs: self.tensors,
            tensors,
            steps,
            arena,
            slots,
            timer,
        })
    }

    /// Every dispatch's params in one uniform buffer (`None` if no dispatch has any): each
    /// block padded to 16 bytes and placed at the adapter's uniform-offset alignment, so
    /// that dispatches bind ranges of one buffer rather than a buffer each. Also returns,
    /// by dispatch and slot, each block's offset and size (zeros for other slots).
    fn params_buffer(&self) -> (Option<wgpu::Buffer>, Vec<Vec<(u64, u64)>>) {
        let align = (self.ctx.limits.min_uniform_buffer_offset_alignment as usize / 4).max(4);
        let mut words: Vec<u32> = Vec::new();
        let at = self
            .pending
            .iter()
            .map(|p| {
                p.binds
                    .iter()
                    .map(|b| match b {
                        Bind::Params(block) => {
                            words.resize(words.len().next_multiple_of(align), 0);
                            let start = words.len();
                            words.extend_from_slice(block);
                            words.resize(start + block.len().div_ceil(4).max(1) * 4, 0);
                            (start as u64 * 4, (words.len() - start) as u64 * 4)
                        }
                        _ => (0, 0),
                    })
                    .collect()
            })
            .collect();
        if words.is_empty() {
            return (None, at);
        }
        let buf = self.ctx.create_buffer(
            "params",
            (words.len() * 4) as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        self.ctx
            .queue
            .write_buffer(&buf, 0, bytemuck::cast_slice(&words));
        (Some(buf), at)
    }

    /// The pipeline and bind group of dispatch `p`; `params` is the plan's uniform buffer
    /// with `p`'s blocks' ranges in it ([`PlanBuilder::params_buffer`]).
    fn build_step(
        &self,
        p: &Pending,
        tensors: &[Option<GpuTensor>],
        params: Option<(&wgpu::Buffer, &Vec<(u64, u64)>)>,
    ) -> Result<Step> {
        let ctx = self.ctx;
        let kinds: Vec<BindKind> = p
            .binds
            .iter()
            .map(|b| match b {
                Bind::Read(_) => BindKind::Read,
                Bind::Unused => BindKind::Unused,
                Bind::Write(_) => BindKind::Write,
                Bind::Params(_) => BindKind::Uniform,
            })
            .collect();
        let pipeline = ctx.pipelines.get(ctx, &p.src, &kinds)?;
        let mut entries = Vec::with_capacity(p.binds.len());
        for (i, b) in p.binds.iter().enumerate() {
            let resource = match b {
                Bind::Read(id) | Bind::Write(id) => {
                    let t = tensors[id.0].as_ref().ok_or_else(|| {
                        Error::Plan(format!("`{}` has no buffer", self.tensors[id.0].label))
                    })?;
                    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &t.buffer,
                        offset: t.offset,
                        size: NonZeroU64::new(t.bytes()),
                    })
                }
                Bind::Params(_) => {
                    // `params_buffer` made the buffer and a range for each block.
                    let (buffer, at) = params.expect("a params block has a buffer");
                    let (offset, size) = at[i];
                    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer,
                        offset,
                        size: NonZeroU64::new(size),
                    })
                }
                Bind::Unused => continue,
            };
            entries.push(wgpu::BindGroupEntry {
                binding: i as u32,
                resource,
            });
        }
        let bind_group = ctx.checked(&format!("binding `{}`", p.label), || {
            ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(&p.label),
                layout: &pipeline.layout,
                entries: &entries,
            })
        })?;
        Ok(Step {
            label: p.label.clone(),
            coop: p.src.is_coop(),
            flops: p.flops,
            pipeline,
            bind_group,
            groups: p.groups,
        })
    }
}

#[cfg(test)]
#[path = "plan_tests.rs"]
mod tests;
