//! Views: tensors over a root's memory with no dispatch and no copy. A whole tensor
//! under another shape (`view`), a range of its rows bound at an offset inside the root's
//! buffer (`view_rows`), and one view over equally spaced planes (`row_planes`). The arena
//! keeps a root alive while any view of it is still read.

use super::{padded_bytes, PlanBuilder, TensorId};
use crate::tensor::numel;

impl PlanBuilder<'_> {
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
        if count == 0 || start + count > rows.first().copied().unwrap_or(0) {
            return None;
        }
        let offset = self.tensors[x.0].view_offset + (start * self.row_bytes(x)) as u64;
        rows[0] = count;
        let align = u64::from(self.ctx.limits.min_storage_buffer_offset_alignment);
        if !offset.is_multiple_of(align) || !self.ends_inside_root(x, offset, &rows) {
            return None;
        }
        Some(self.view_at(label, x, &rows, offset))
    }

    /// Whether `x` starts at a multiple of 16 bytes of its buffer, so that a shader may
    /// read it as `vec4` of f32 or f16.
    pub fn vec4_aligned(&self, x: TensorId) -> bool {
        self.tensors[x.0].view_offset.is_multiple_of(16)
    }

    /// The least row count >= `rows` of rows of `row_bytes` bytes at which a plane of a
    /// buffer starts at an offset the adapter binds: how far apart to put planes that
    /// [`PlanBuilder::view_rows`] must view.
    pub fn bindable_rows(&self, rows: usize, row_bytes: usize) -> usize {
        let align = self.ctx.limits.min_storage_buffer_offset_alignment as usize;
        let step = align / gcd(row_bytes, align);
        rows.div_ceil(step) * step
    }

    /// Whether `parts` (one shape and dtype, at least one) are row views of one root at
    /// one stride, part i starting `i * stride` rows after the first: then a view of the
    /// rows from the first part's start to the last one's end, and `stride`.
    pub fn row_planes(&mut self, label: &str, parts: &[TensorId]) -> Option<(TensorId, usize)> {
        let first = *parts.first()?;
        let shape = self.shape(first).to_vec();
        let row_bytes = self.row_bytes(first) as u64;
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
        let at = offset(first);
        if !self.ends_inside_root(first, at, &rows) {
            return None;
        }
        Some((self.view_at(label, first, &rows, at), stride))
    }

    /// Bytes of one row of `x` (all its dims but the first).
    fn row_bytes(&self, x: TensorId) -> usize {
        numel(&self.shape(x)[1..]) * self.dtype(x).size()
    }

    /// Whether a binding of `shape` at `offset` in `x`'s root (rounded up to 4 bytes, as
    /// bindings are) ends inside the root's memory.
    fn ends_inside_root(&self, x: TensorId, offset: u64, shape: &[usize]) -> bool {
        let root = &self.tensors[self.root(x)];
        offset + padded_bytes(shape, root.dtype) <= padded_bytes(&root.shape, root.dtype)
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
}

/// Greatest common divisor.
fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}
