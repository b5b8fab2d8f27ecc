//! How a memory-bound kernel reads a tensor: one element at a time, or four at a time
//! through a read4 part that declares the bound element `V4` and its widening `widen4`
//! to `vec4<f32>`:
//! - `shaders/read4_vec4.wgsl`: `vec4<T>`, on GPUs, which convert f16 as they load;
//! - `shaders/read4_f16_words.wgsl`: f16 as two u32 words, decoded with integer
//!   arithmetic, on CPU adapters ([`GpuContext::packs_f16_loads`]).
//!
//! [`GpuContext::packs_f16_loads`]: crate::gpu::GpuContext::packs_f16_loads

use crate::gpu::{PlanBuilder, TensorId};
use crate::tensor::DType;

const VEC4: &str = include_str!("../../shaders/read4_vec4.wgsl");
const F16_WORDS: &str = include_str!("../../shaders/read4_f16_words.wgsl");

/// How a kernel reads the tensors it streams.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reads {
    /// One element at a time: any length, any alignment.
    Single,
    /// Four at a time as `vec4<T>`.
    Vec4,
    /// Four f16 at a time as two u32 words.
    F16Words,
}

impl Reads {
    /// The reads for tensors of dtype `t` whose contiguous runs are `len` long, all of
    /// `tensors` bound where they start: four at a time where `len` is a multiple of 4
    /// and every tensor starts 16-byte aligned, as f16 words on adapters that pack.
    pub(crate) fn pick(pb: &PlanBuilder, t: DType, len: usize, tensors: &[TensorId]) -> Reads {
        if !len.is_multiple_of(4) || !tensors.iter().all(|&x| pb.vec4_aligned(x)) {
            Reads::Single
        } else if t == DType::F16 && pb.ctx().packs_f16_loads() {
            Reads::F16Words
        } else {
            Reads::Vec4
        }
    }

    /// The read4 part, `None` for `Single`.
    pub(crate) fn part(self) -> Option<&'static str> {
        match self {
            Reads::Single => None,
            Reads::Vec4 => Some(VEC4),
            Reads::F16Words => Some(F16_WORDS),
        }
    }

    /// The reads a kernel of element type `t` may be built with, for validation.
    pub(crate) fn choices(t: DType) -> &'static [Reads] {
        match t {
            DType::F16 => &[Reads::Single, Reads::Vec4, Reads::F16Words],
            _ => &[Reads::Single, Reads::Vec4],
        }
    }
}
