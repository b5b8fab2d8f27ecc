//! GPU tensors: a buffer, a shape and a dtype, with upload and download helpers.

use std::sync::Arc;

use super::context::GpuContext;
use crate::error::{Error, Result};
use crate::tensor::{numel, DType, HostTensor};

/// Usage flags of every tensor buffer: bindable as storage, copyable both ways.
pub const TENSOR_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// A dense row-major tensor in a GPU buffer. Several tensors may view one buffer (the
/// arena reuses memory); each starts at offset 0.
#[derive(Clone, Debug)]
pub struct GpuTensor {
    pub buffer: Arc<wgpu::Buffer>,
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
            shape: shape.to_vec(),
            dtype,
        }
    }

    /// Allocates a tensor and uploads `host` into it, converting to `dtype`.
    pub fn upload(ctx: &GpuContext, label: &str, host: &HostTensor, dtype: DType) -> Self {
        let t = GpuTensor::empty(ctx, label, &host.shape, dtype);
        // Same shape by construction, so the length check in `write` cannot fail.
        t.write(ctx, &host.data)
            .expect("upload into a tensor of its own shape");
        t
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
        if values.len() != self.numel() {
            return Err(Error::Plan(format!(
                "writing {} values into a tensor of shape {:?}",
                values.len(),
                self.shape
            )));
        }
        let mut bytes = self.dtype.encode(values);
        bytes.resize(self.bytes() as usize, 0);
        ctx.queue.write_buffer(&self.buffer, 0, &bytes);
        Ok(())
    }

    /// Copies the tensor back to the host as f32. Waits for the device.
    pub fn download(&self, ctx: &GpuContext) -> Result<HostTensor> {
        let size = self.bytes();
        // A staging buffer per download: downloads are for tests, dumps and tools; the
        // per-frame path reads its outputs through buffers the plan owns.
        let staging = ctx.create_buffer(
            "download",
            size,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.buffer, 0, &staging, 0, size);
        ctx.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver waits below; a send error means it is gone, nothing to do.
            let _ = tx.send(r);
        });
        ctx.wait()?;
        rx.recv()
            .map_err(|_| Error::Gpu("download: map callback never ran".into()))?
            .map_err(|e| Error::Gpu(format!("download: mapping failed: {e}")))?;
        let view = staging
            .get_mapped_range(..)
            .map_err(|e| Error::Gpu(format!("download: {e}")))?;
        let mut data = self.dtype.decode(&view);
        data.truncate(self.numel());
        drop(view);
        staging.unmap();
        Ok(HostTensor::new(&self.shape, data))
    }
}
