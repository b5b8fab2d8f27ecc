//! Plans: a static graph of dispatches, recorded once per model configuration and input
//! size. Building one makes every buffer, pipeline and bind group; running it only encodes
//! the dispatches into one compute pass and submits once.

use std::num::NonZeroU64;
use std::sync::Arc;

use super::arena::{self, Assignment, Lifetime};
use super::context::GpuContext;
use super::pipeline::{BindKind, Pipeline};
use super::shader::ShaderSource;
use super::tensor::{padded_bytes, GpuTensor, TENSOR_USAGE};
use super::timing::Timer;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType, HostTensor};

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
    /// An optional input the variant does not read; a small placeholder is bound.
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
}

impl<'c> PlanBuilder<'c> {
    pub fn new(ctx: &'c GpuContext) -> Self {
        PlanBuilder {
            ctx,
            tensors: Vec::new(),
            pending: Vec::new(),
            stage: String::new(),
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

    /// `x`'s memory under another shape of as many elements: no dispatch, no copy. It is
    /// an input, constant or intermediate as `x` is, and reading it reads `x`.
    pub fn view(&mut self, label: &str, x: TensorId, shape: &[usize]) -> TensorId {
        debug_assert_eq!(
            numel(shape),
            numel(self.shape(x)),
            "a view has x's element count"
        );
        let offset = self.tensors[x.0].view_offset;
        self.view_at(label, x, shape, offset)
    }

    /// Rows `start..start + count` of `x` (split along its first dim) as a tensor of
    /// their own over `x`'s memory, where the adapter can bind them there: `None` unless
    /// their start is a multiple of its storage-offset alignment and their binding
    /// (rounded up to 4 bytes) ends inside the root (then the caller copies).
    pub fn view_rows(
        &mut self,
        label: &str,
        x: TensorId,
        start: usize,
        count: usize,
    ) -> Option<TensorId> {
        let mut rows = self.shape(x).to_vec();
        let dtype = self.dtype(x);
        let row_bytes = (numel(&rows[1..]) * dtype.size()) as u64;
        let offset = self.tensors[x.0].view_offset + start as u64 * row_bytes;
        let align = u64::from(self.ctx.limits.min_storage_buffer_offset_alignment);
        let root = &self.tensors[self.root(x)];
        let root_end = padded_bytes(&root.shape, root.dtype);
        if count == 0 || start + count > rows.first().copied().unwrap_or(0) {
            return None;
        }
        rows[0] = count;
        if !offset.is_multiple_of(align) || offset + padded_bytes(&rows, dtype) > root_end {
            return None;
        }
        Some(self.view_at(label, x, &rows, offset))
    }

    /// Whether `parts` (one shape and dtype, at least one) are row views of one root at
    /// one stride, part i starting `i * stride` rows after the first: then a view of the
    /// rows from the first part's start to the last one's end, and `stride`.
    pub fn row_planes(&mut self, label: &str, parts: &[TensorId]) -> Option<(TensorId, usize)> {
        let first = *parts.first()?;
        let shape = self.shape(first).to_vec();
        let row_bytes = (numel(&shape[1..]) * self.dtype(first).size()) as u64;
        let root = self.tensors[first.0].view_of?;
        let offset = |id: TensorId| self.tensors[id.0].view_offset;
        let stride_bytes = parts
            .get(1)
            .map_or(0, |&p| offset(p).wrapping_sub(offset(first)));
        let same = parts.iter().enumerate().all(|(i, &p)| {
            let d = &self.tensors[p.0];
            d.view_of == Some(root)
                && d.shape == shape
                && d.dtype == self.tensors[first.0].dtype
                && d.view_offset == offset(first) + i as u64 * stride_bytes
        });
        if !same || row_bytes == 0 || !stride_bytes.is_multiple_of(row_bytes) {
            return None;
        }
        // One part is its own plane; more must not overlap.
        let stride = match parts.len() {
            1 => shape[0],
            _ => (stride_bytes / row_bytes) as usize,
        };
        if stride < shape[0] {
            return None;
        }
        let mut rows = shape;
        rows[0] += (parts.len() - 1) * stride;
        let r = &self.tensors[root];
        if offset(first) + padded_bytes(&rows, r.dtype) > padded_bytes(&r.shape, r.dtype) {
            return None;
        }
        Some((self.view_at(label, first, &rows, offset(first)), stride))
    }

    fn view_at(&mut self, label: &str, x: TensorId, shape: &[usize], offset: u64) -> TensorId {
        let root = self.root(x);
        let d = &self.tensors[root];
        let (kind, dtype, constant) = (d.kind, d.dtype, d.constant.clone());
        let id = self.add(label, shape, dtype, kind, constant);
        self.tensors[id.0].view_of = Some(root);
        self.tensors[id.0].view_offset = offset;
        id
    }

    /// A tensor the host writes before each run (an image, a token batch).
    pub fn input(&mut self, label: &str, shape: &[usize], dtype: DType) -> TensorId {
        self.add(label, shape, dtype, Kind::Input, None)
    }

    /// A constant (weights, tables), uploaded now and never written by a dispatch.
    pub fn constant(&mut self, label: &str, host: &HostTensor, dtype: DType) -> TensorId {
        let t = GpuTensor::upload(self.ctx, label, host, dtype);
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

    /// Allocates the arena, compiles the pipelines and creates every bind group.
    pub fn finish(self) -> Result<Plan> {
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
        let needs_placeholder = self
            .pending
            .iter()
            .any(|p| p.binds.iter().any(|b| matches!(b, Bind::Unused)));
        let placeholder =
            needs_placeholder.then(|| ctx.create_buffer("unused binding", 16, TENSOR_USAGE));
        let mut steps = Vec::with_capacity(self.pending.len());
        for p in &self.pending {
            steps.push(self.build_step(p, &tensors, placeholder.as_ref())?);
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

    fn build_step(
        &self,
        p: &Pending,
        tensors: &[Option<GpuTensor>],
        placeholder: Option<&wgpu::Buffer>,
    ) -> Result<Step> {
        let ctx = self.ctx;
        let kinds: Vec<BindKind> = p
            .binds
            .iter()
            .map(|b| match b {
                Bind::Read(_) | Bind::Unused => BindKind::Read,
                Bind::Write(_) => BindKind::Write,
                Bind::Params(_) => BindKind::Uniform,
            })
            .collect();
        let pipeline = ctx.pipelines.get(ctx, &p.src, &kinds)?;
        let uniforms: Vec<Option<wgpu::Buffer>> = p
            .binds
            .iter()
            .map(|b| match b {
                Bind::Params(words) => {
                    let mut w = words.clone();
                    w.resize(words.len().div_ceil(4).max(1) * 4, 0);
                    let buf = ctx.create_buffer(
                        &format!("{} params", p.label),
                        (w.len() * 4) as u64,
                        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                    );
                    ctx.queue.write_buffer(&buf, 0, bytemuck::cast_slice(&w));
                    Some(buf)
                }
                _ => None,
            })
            .collect();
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
                // Both were created above for exactly these cases.
                Bind::Params(_) => uniforms[i]
                    .as_ref()
                    .expect("uniform made above")
                    .as_entire_binding(),
                Bind::Unused => placeholder
                    .expect("placeholder made above")
                    .as_entire_binding(),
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

/// One recorded dispatch.
pub(crate) struct Step {
    pub label: String,
    /// Whether the kernel runs on cooperative matrices.
    pub coop: bool,
    /// Credited by [`PlanBuilder::count_flops`].
    pub flops: u64,
    pipeline: Arc<Pipeline>,
    bind_group: wgpu::BindGroup,
    groups: [u32; 3],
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
    descs: Vec<Desc>,
    tensors: Vec<Option<GpuTensor>>,
    steps: Vec<Step>,
    arena: Assignment,
    slots: Vec<Arc<wgpu::Buffer>>,
    timer: Option<Timer>,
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
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for s in &self.steps {
                    s.encode(&mut pass);
                }
            }
            ctx.queue.submit([enc.finish()]);
        })
    }

    /// Encodes every dispatch as [`Plan::run`] does and drops the commands unsubmitted:
    /// the host's encoding cost of a frame, for benchmarks.
    pub fn encode_only(&self, ctx: &GpuContext) -> Result<()> {
        ctx.checked("encoding the plan", || {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                for s in &self.steps {
                    s.encode(&mut pass);
                }
            }
            drop(enc.finish());
        })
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

#[cfg(test)]
#[path = "plan_tests.rs"]
mod tests;
