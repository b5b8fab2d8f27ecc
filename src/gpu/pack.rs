//! Read-only tensors packed into ranges of a few shared buffers ([`Packer`]).
//!
//! A dispatch's host cost grows with the distinct buffers it binds: wgpu tracks each one
//! and the driver binds each one anew (`cargo bench --bench encode`). Weights and tables
//! are only ever read, so many of them can live in one buffer, each bound at its own
//! offset. (Tensors a dispatch writes cannot: wgpu forbids binding one buffer read-only
//! and writable in one dispatch, whatever the ranges.)

use std::sync::Arc;

use super::context::GpuContext;
use super::tensor::{padded_bytes, GpuTensor, TENSOR_USAGE};
use crate::tensor::{DType, HostTensor};

/// Size of the first chunk; later ones double up to [`MAX_CHUNK`], so that a small model
/// reserves little and a large one a handful of buffers.
const MIN_CHUNK: u64 = 1 << 20;
/// Size of the largest chunk. A tensor bigger than this gets a buffer of its own.
const MAX_CHUNK: u64 = 16 << 20;

/// Places read-only tensors at aligned offsets of shared buffers (chunks), first fit.
pub struct Packer {
    chunks: Vec<Chunk>,
    /// Bytes of every buffer made so far: the chunks and tensors alone.
    reserved: u64,
    min_chunk: u64,
    max_chunk: u64,
}

struct Chunk {
    buffer: Arc<wgpu::Buffer>,
    /// Bytes from the start that are taken.
    used: u64,
}

impl Default for Packer {
    fn default() -> Self {
        Packer::with_chunks(MIN_CHUNK, MAX_CHUNK)
    }
}

impl Packer {
    /// A packer whose chunks grow from `min_chunk` to `max_chunk` bytes (tests use small
    /// ones; [`Packer::default`] is what plans and weights use).
    pub fn with_chunks(min_chunk: u64, max_chunk: u64) -> Self {
        Packer {
            chunks: Vec::new(),
            reserved: 0,
            min_chunk,
            max_chunk: max_chunk.max(min_chunk),
        }
    }

    /// Uploads `host` (converted to `dtype`) into the first chunk with room for it, a
    /// new chunk if none has, or a buffer of its own if it is larger than a chunk gets.
    /// The tensor starts at a multiple of the adapter's storage-offset alignment.
    pub fn upload(
        &mut self,
        ctx: &GpuContext,
        label: &str,
        host: &HostTensor,
        dtype: DType,
    ) -> GpuTensor {
        let bytes = padded_bytes(&host.shape, dtype);
        let max_chunk = self.max_chunk.min(ctx.limits.max_buffer_size);
        if bytes > max_chunk {
            self.reserved += bytes;
            return GpuTensor::upload(ctx, label, host, dtype);
        }
        let align = u64::from(ctx.limits.min_storage_buffer_offset_alignment).max(4);
        let fits = |c: &Chunk| c.used.next_multiple_of(align) + bytes <= c.buffer.size();
        let i = match self.chunks.iter().position(fits) {
            Some(i) => i,
            None => {
                // As large as all reserved so far (which doubles it), within the bounds,
                // and never smaller than the tensor (at offset 0 in it).
                let size = self.reserved.max(self.min_chunk).min(max_chunk).max(bytes);
                let name = format!("packed constants {}", self.chunks.len());
                let buffer = Arc::new(ctx.create_buffer(&name, size, TENSOR_USAGE));
                self.reserved += size;
                self.chunks.push(Chunk { buffer, used: 0 });
                self.chunks.len() - 1
            }
        };
        let c = &mut self.chunks[i];
        let offset = c.used.next_multiple_of(align);
        c.used = offset + bytes;
        let t = GpuTensor {
            buffer: c.buffer.clone(),
            offset,
            shape: host.shape.clone(),
            dtype,
        };
        t.fill(ctx, host);
        t
    }

    /// Bytes of the buffers made so far (chunks whole, and tensors with a buffer of their
    /// own): the device memory the packed tensors hold.
    pub fn reserved(&self) -> u64 {
        self.reserved
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::testing::gpu;

    #[test]
    fn packed_tensors_keep_their_values_in_disjoint_aligned_ranges() {
        let ctx = gpu();
        let align = u64::from(ctx.limits.min_storage_buffer_offset_alignment);
        let mut rng = Rng::new(crate::testing::seed());
        // Chunks of 1 to 4 KiB, so that every branch runs: small tensors (1 to 100 f16,
        // odd sizes padded to 4 bytes) fill chunks first fit, tails of earlier chunks
        // included; medium ones (1500 f16, 3000 bytes) make chunks sized to them while
        // the chunks are small; large ones (3000 f16, 6000 bytes) get a buffer each.
        let mut packer = Packer::with_chunks(1024, 4096);
        let mut placed = Vec::new();
        for i in 0..60 {
            let n = match i % 20 {
                19 => 3000,
                3 | 11 => 1500,
                _ => 1 + rng.below(100),
            };
            let host = HostTensor::new(&[n], (0..n).map(|_| rng.normal()).collect());
            let t = packer.upload(ctx, &format!("t{i}"), &host, DType::F16);
            placed.push((host, t));
        }
        let count = |n: usize| placed.iter().filter(|(h, _)| h.data.len() == n).count();
        let (large, medium) = (count(3000), count(1500));
        let packed = placed.len() - large;
        // A large tensor has a buffer of its own, and at most each medium one a chunk. A
        // chunk made for a small tensor (at most 200 bytes, 456 with alignments up to
        // 256, the most WebGPU allows) keeps room for another in its 1024 bytes or more,
        // so no second such chunk is made while one holds a single tensor: those chunks
        // hold two tensors each but the last.
        assert!(align <= 256, "alignment {align}");
        // Each distinct buffer, with its size.
        let buffers: std::collections::HashMap<_, _> = placed
            .iter()
            .map(|(_, t)| (Arc::as_ptr(&t.buffer), t.buffer.size()))
            .collect();
        assert!(
            buffers.len() <= large + medium + packed.div_ceil(2),
            "{} buffers for {} tensors, {large} of them large and {medium} medium",
            buffers.len(),
            placed.len()
        );
        for (i, (host, t)) in placed.iter().enumerate() {
            assert_eq!(t.offset % align, 0, "tensor {i} at {}", t.offset);
            assert!(
                t.offset + t.bytes() <= t.buffer.size(),
                "tensor {i} ends outside"
            );
            for (j, (_, u)) in placed[..i].iter().enumerate() {
                let disjoint = t.offset + t.bytes() <= u.offset || u.offset + u.bytes() <= t.offset;
                assert!(
                    !Arc::ptr_eq(&t.buffer, &u.buffer) || disjoint,
                    "tensors {i} and {j} overlap"
                );
            }
            // Every value survives exactly as its f16 rounding: a range written over by
            // a later tensor would not.
            let want: Vec<f32> = DType::F16.decode(&DType::F16.encode(&host.data));
            assert_eq!(t.download(ctx).unwrap().data, want, "tensor {i}");
        }
        assert_eq!(packer.reserved(), buffers.values().sum::<u64>());
    }
}
