//! Which steps of the network the GPU plan computes in f32 rather than f16.
//!
//! The decoder turns two query vectors into mask logits of large magnitude (rms ~8: a
//! dot product of 256 mask-embedding values with 256 mask features per pixel), and those
//! logits decide both the final map (through their sigmoid) and which keys the next
//! layer hides, so their absolute error is what the final map sees. Issue 10 measured
//! where it comes from (`precision_tests::precision_table`): mostly from the backbones,
//! whose residual streams were rounded to f16 at each of 24 adds, and whose CLS error
//! SAG's softmax at tau 0.07 carries into the text, the queries and the OT costs; the
//! decoder's own steps remove most of the rest. Every step here is cheap in f32: the
//! streams are 1025 x 768 per backbone, the queries two rows, the logits 2 x 128 x 128.
//! The last one, the backbones' GEMM inputs, halves the CLS error once the streams are
//! f32 (the f16 rounding of the norms' outputs is then what is left); the tiled core
//! converts every operand to f32 anyway, so it costs memory traffic only, and only where
//! the GEMMs do not run on cooperative matrices ([`Precision::for_context`]).
//!
//! The CPU reference is f32 throughout, so its casts are no-ops; the flags matter only
//! on the GPU.

use super::backend::Backend;
use crate::error::Result;
use crate::gpu::GpuContext;
use crate::tensor::DType;

/// f32 (true) or f16 (false) for each candidate step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Precision {
    /// The backbones' residual streams [1025, 768]: every block adds its attention and
    /// MLP branches to an f32 stream; the norms still hand f16 to the GEMMs.
    pub residual: bool,
    /// The backbones' branch intermediates: q, k, v (through RoPE and attention), the
    /// attention output, and SwiGLU's two inputs and product, in f32 up to the norms that
    /// feed the next GEMM (f16 operands everywhere still).
    pub branches: bool,
    /// The backbones' GEMM inputs: the four norms of every block (in front of q/k/v,
    /// the attention projection, the MLP and w3) write f32, so those GEMMs read f32
    /// activations against f16 weights. The cooperative core takes f16 operands only,
    /// so these GEMMs would run on the tiled core ([`Precision::for_context`]).
    pub gemm_in: bool,
    /// The pixel decoder's outputs: the memory levels (its final LayerNorm, and from them
    /// the masked attention's keys and values) and the mask features [256, 128, 128].
    pub pixel_out: bool,
    /// The transformer decoder's query stream: every layer's projections, attention
    /// outputs, norms and FFN on the two queries, `post_norm` and the class logits.
    pub query: bool,
    /// The `mask_embed` MLP.
    pub mask_embed: bool,
    /// The mask einsum's output, the mask logits [Q, 128, 128].
    pub mask_logits: bool,
    /// The masks resized to the next layer's level and thresholded at sigmoid 0.5 there.
    pub mask_resize: bool,
}

impl Precision {
    /// Every step in f16 (as the engine was before issue 10).
    pub const F16: Self = Precision {
        residual: false,
        branches: false,
        gemm_in: false,
        pixel_out: false,
        query: false,
        mask_embed: false,
        mask_logits: false,
        mask_resize: false,
    };

    /// Every step in f32.
    pub const F32: Self = Precision {
        residual: true,
        branches: true,
        gemm_in: true,
        pixel_out: true,
        query: true,
        mask_embed: true,
        mask_logits: true,
        mask_resize: true,
    };

    /// What the engine runs on an adapter without cooperative matrices: every step in
    /// f32 (see the module doc and issue 10's table). [`Self::for_context`] picks.
    pub const DEFAULT: Self = Self::F32;

    /// What the engine runs on `ctx`: [`Self::DEFAULT`], except that where the GEMMs run
    /// on cooperative matrices their inputs stay f16 ([`Self::gemm_in`] off), since that
    /// core takes f16 operands only and f32 inputs would send the backbones' GEMMs back
    /// to the tiled core. Issue 10's table has the cooperative path within its bounds
    /// without them.
    pub fn for_context(ctx: &GpuContext) -> Self {
        Precision {
            gemm_in: ctx.coop.is_none(),
            ..Self::DEFAULT
        }
    }

    /// All in f16 but the step named `step` (one of [`Self::STEPS`]).
    pub fn only(step: &str) -> Option<Self> {
        let mut p = Self::F16;
        let flag = match step {
            "residual" => &mut p.residual,
            "branches" => &mut p.branches,
            "gemm_in" => &mut p.gemm_in,
            "pixel_out" => &mut p.pixel_out,
            "query" => &mut p.query,
            "mask_embed" => &mut p.mask_embed,
            "mask_logits" => &mut p.mask_logits,
            "mask_resize" => &mut p.mask_resize,
            _ => return None,
        };
        *flag = true;
        Some(p)
    }

    /// The names [`Self::only`] takes.
    pub const STEPS: [&'static str; 8] = [
        "residual",
        "branches",
        "gemm_in",
        "pixel_out",
        "query",
        "mask_embed",
        "mask_logits",
        "mask_resize",
    ];
}

impl Default for Precision {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// f32 where `f32` holds, else f16.
pub fn dtype(f32: bool) -> DType {
    if f32 {
        DType::F32
    } else {
        DType::F16
    }
}

/// `x` as f32 where `f32` holds, else as f16; a cast is recorded only where the dtype
/// changes.
pub fn at<B: Backend>(be: &mut B, x: &B::T, f32: bool) -> Result<B::T> {
    be.cast(x, dtype(f32))
}

#[cfg(test)]
#[path = "precision_tests.rs"]
mod tests;
