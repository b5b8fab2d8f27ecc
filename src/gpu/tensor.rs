//! GPU tensors: a buffer, a shape and a dtype, with upload and download helpers.

use std::sync::Arc;

use super::context::GpuContext;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType, HostTensor};

/// Usage flags of every tensor buffer: bindable as storage, copyable both ways.
pub const TENSOR_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// A dense row-major tensor in a GPU buffer. Several tensors may share one buffer (the
/// arena reuses memory, and a plan's row views sit inside their root's buffer).
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: Arc<wgpu::Buffer>,
    /// Where the tensor starts in `buffer`, in bytes: 0, or a multiple of the adapter's
    /// storage-binding offset alignment for a view of rows.
    pub offset: u64,
    pub shape: Vec<usize>,
    pub dtype: DType,
}

/// Bytes a tensor occupies, rounded up to the 4-byte granularity of storage bindings.
pub fn padded_bytes(shape: &[usize], dtype: DType) -> u64 {
    ((numel(shape) * dtype.size()) as u64).div_ceil(4) * 4
}

impl GpuTensor {
    /// Allocates an uninitialised tensor.
    pub fn empty(ctx: &GpuContext, label: &str, shape: &[usize], dtype: DType) -> Self {
        let buffer = ctx.create_buffer(label, padded_bytes(shape, dtype), TENSOR_USAGE);
        GpuTensor {
            buffer: Arc::new(buffer),
            offset: 0,
            shape: shape.to_vec(),
            dtype,
        }
    }

    /// Allocates a tensor and uploads `host` into it, converting to `dtype`.
    pub fn upload(ctx: &GpuContext, label: &str, host: &HostTensor, dtype: DType) -> Self {
        let t = GpuTensor::empty(ctx, label, &host.shape, dtype);
        t.fill(ctx, host);
        t
    }

    /// Queues a write of `host`, a tensor of this one's shape by construction (its
    /// maker's), so that the length check cannot fail. (A lost device shows at the
    /// plan's first checked call.)
    pub(super) fn fill(&self, ctx: &GpuContext, host: &HostTensor) {
        let bytes = self.encoded(&host.data).expect("a tensor of its own shape");
        ctx.queue.write_buffer(&self.buffer, self.offset, &bytes);
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        numel(&self.shape)
    }

    /// Bytes bound for this tensor (a multiple of 4).
    pub fn bytes(&self) -> u64 {
        padded_bytes(&self.shape, self.dtype)
    }

    /// Queues a write of `values` (converted to this tensor's dtype).
    pub fn write(&self, ctx: &GpuContext, values: &[f32]) -> Result<()> {
        let bytes = self.encoded(values)?;
        ctx.checked("uploading an input", || {
            ctx.queue.write_buffer(&self.buffer, self.offset, &bytes)
        })
    }

    /// `values` in this tensor's dtype, padded to its bytes; a length other than its
    /// element count is an error.
    fn encoded(&self, values: &[f32]) -> Result<Vec<u8>> {
        if values.len() != self.numel() {
            return Err(Error::Plan(format!(
                "writing {} values into a tensor of shape {:?}",
                values.len(),
                self.shape
            )));
        }
        let mut bytes = self.dtype.encode(values);
        bytes.resize(self.bytes() as usize, 0);
        Ok(bytes)
    }

    /// Copies the tensor back to the host as f32. Waits for the device. A staging buffer
    /// per call: for tests, dumps and tools (frames read through a [`ReadBack`]).
    pub fn download(&self, ctx: &GpuContext) -> Result<HostTensor> {
        let mut v = ReadBack::new(ctx, vec![self.clone()]).read(ctx)?;
        Ok(v.pop().expect("one tensor in, one out"))
    }
}

/// Reads a fixed set of tensors back in one copy, one submit and one map, through a
/// staging buffer made once: the per-frame read-back allocates nothing. [`ReadBack::start`]
/// copies the tensors' values as the work submitted so far leaves them, without waiting;
/// [`ReadBack::finish`] waits for that copy alone, so that later submissions may still
/// be running.
pub struct ReadBack {
    staging: wgpu::Buffer,
    /// Each tensor and its byte offset in `staging`.
    parts: Vec<(GpuTensor, u64)>,
    /// The started copy: its submission and the map callback's result.
    pending: Option<Pending>,
}

type MapResult = std::result::Result<(), wgpu::BufferAsyncError>;

struct Pending {
    submission: wgpu::SubmissionIndex,
    mapped: std::sync::mpsc::Receiver<MapResult>,
}

impl ReadBack {
    pub fn new(ctx: &GpuContext, tensors: Vec<GpuTensor>) -> Self {
        let mut offset = 0;
        let parts: Vec<(GpuTensor, u64)> = tensors
            .into_iter()
            .map(|t| {
                let at = offset;
                offset += t.bytes(); // a multiple of 4, as copies require
                (t, at)
            })
            .collect();
        let staging = ctx.create_buffer(
            "read-back",
            offset,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        ReadBack {
            staging,
            parts,
            pending: None,
        }
    }

    /// Whether a copy was started and not yet finished.
    pub fn is_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Submits the copy of the tensors' values (after all work submitted before it) and
    /// asks for the staging buffer's mapping; returns at once. An error if one is already
    /// started.
    pub fn start(&mut self, ctx: &GpuContext) -> Result<()> {
        if self.pending.is_some() {
            return Err(Error::Plan("read-back: a copy is already in flight".into()));
        }
        let submission = ctx.checked("reading back the outputs", || {
            let mut enc = ctx.device.create_command_encoder(&Default::default());
            for (t, at) in &self.parts {
                enc.copy_buffer_to_buffer(&t.buffer, t.offset, &self.staging, *at, t.bytes());
            }
            ctx.queue.submit([enc.finish()])
        })?;
        let (tx, rx) = std::sync::mpsc::channel();
        self.staging.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver waits in `finish`; a send error means it is gone, nothing to do.
            let _ = tx.send(r);
        });
        self.pending = Some(Pending {
            submission,
            mapped: rx,
        });
        Ok(())
    }

    /// Waits for the started copy (not for anything submitted after it) and returns the
    /// values, in the order given to [`ReadBack::new`].
    pub fn finish(&mut self, ctx: &GpuContext) -> Result<Vec<HostTensor>> {
        let p = self
            .pending
            .take()
            .ok_or_else(|| Error::Plan("read-back: no copy was started".into()))?;
        ctx.wait_for(p.submission)?;
        p.mapped
            .recv()
            .map_err(|_| Error::Gpu("read-back: map callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("read-back: mapping failed: {e}")))?;
        let out = {
            let view = self
                .staging
                .get_mapped_range(..)
                .map_err(|e| Error::Gpu(format!("read-back: {e}")))?;
            self.parts
                .iter()
                .map(|(t, at)| {
                    let bytes = &view[*at as usize..(*at + t.bytes()) as usize];
                    let mut data = t.dtype.decode(bytes);
                    data.truncate(t.numel());
                    HostTensor::new(&t.shape, data)
                })
                .collect()
        };
        self.staging.unmap();
        Ok(out)
    }

    /// The tensors' values after all work submitted so far: [`ReadBack::start`], then
    /// [`ReadBack::finish`].
    pub fn read(&mut self, ctx: &GpuContext) -> Result<Vec<HostTensor>> {
        self.start(ctx)?;
        self.finish(ctx)
    }
}
