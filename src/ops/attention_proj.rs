//! The split attention computing its queries from their Linear layer's input
//! (`shaders/attention_q_proj.wgsl`): the decoders' cross-attention of their few queries,
//! where the q projection alone would be a GEMM dispatch of [2, 256] @ [256, 256].
//!
//! `attention(x' @ w^T + bias, k, v)` with x [Nq, K] as the queries' input, x' = x, x +
//! a tensor of its shape (a position embedding) or x LayerNorm-ed; `w` [N, K] (Linear
//! layout), `bias` \[N], N = heads * head_dim. The queries are rounded to x's dtype, as the
//! GEMM that computes them stores them, and computed with the plain GEMM core's
//! arithmetic in its order: they are the bits that GEMM writes, so the attention is the
//! one it would have run on them. Nq <= [`super::SPLIT_MAX_QUERIES`] (the split kernel).

use super::{record, Attention, Query};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, GpuContext, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::DType;

const SHADER: &str = include_str!("../../shaders/attention_q_proj.wgsl");

/// How the queries' Linear layer reads its input.
#[derive(Clone, Copy, Debug)]
pub enum QueryInput {
    AsIs,
    /// x plus a tensor of x's shape (f16 or f32).
    Add(TensorId),
    /// Each row of x LayerNorm-ed: weights \[K] of `w`'s dtype, statistics in f32.
    Norm {
        gamma: TensorId,
        beta: TensorId,
        eps: f32,
    },
}

/// The queries' Linear layer that [`projected_attention`] runs in its kernel.
#[derive(Clone, Copy, Debug)]
pub struct QueryProj {
    /// [N, K], f16 or f32.
    pub w: TensorId,
    /// \[N], of `w`'s dtype.
    pub bias: Option<TensorId>,
    pub input: QueryInput,
}

/// Storage buffers the kernel binds: the split kernel's five and the layer's five.
const BUFFERS: u32 = 10;

/// Whether the adapter binds as many storage buffers as [`projected_attention`] needs.
pub fn projected_fits(ctx: &GpuContext) -> bool {
    ctx.limits.max_storage_buffers_per_shader_stage >= BUFFERS
}

/// Records `attention(x' @ w^T + bias, k, v)` (see the module doc) on the split kernel.
/// `opt.kernel` must resolve to it; k, v, the mask and the output are as for
/// [`super::attention`], the output of x's dtype.
pub fn projected_attention(
    pb: &mut PlanBuilder,
    x: TensorId,
    proj: &QueryProj,
    [k, v]: [TensorId; 2],
    opt: &Attention,
) -> Result<TensorId> {
    Ok(record(pb, Query::Projected(x, proj), [k, v], opt, false)?.0)
}

/// The defines of the kernel's part: how x is read, whether there is a bias, the
/// weights' type.
#[derive(Clone, Copy, Debug)]
pub(super) struct Defines {
    /// The added tensor's dtype, if any.
    add: Option<DType>,
    norm: bool,
    bias: bool,
    weights: DType,
}

impl Defines {
    pub(super) fn define(self, src: ShaderSource) -> ShaderSource {
        src.part(SHADER)
            .bool("Q_ADD", self.add.is_some())
            .alias("TADD", self.add.unwrap_or(DType::F16).wgsl())
            .bool("Q_NORM", self.norm)
            .bool("Q_BIAS", self.bias)
            .alias("TW", self.weights.wgsl())
    }
}

impl QueryProj {
    /// Checks the layer against its input `x` and returns the queries' shape [Nq, N].
    pub(super) fn check(&self, pb: &PlanBuilder, x: TensorId) -> Result<Vec<usize>> {
        let (sx, sw) = (pb.shape(x).to_vec(), pb.shape(self.w).to_vec());
        let tw = pb.dtype(self.w);
        let bad = |d: String| {
            shape_err(
                "attention",
                format!("queries' input {sx:?}, their Linear {sw:?}: {d}"),
            )
        };
        if !projected_fits(pb.ctx()) {
            return Err(bad(format!(
                "the adapter binds fewer than {BUFFERS} storage buffers"
            )));
        }
        if sx.len() != 2 || sw.len() != 2 || sw[1] != sx[1] || sx[1] == 0 {
            return Err(bad("need x [Nq, K] and w [N, K]".into()));
        }
        let vector =
            |t: TensorId, what: &str, len: usize| match pb.shape(t) == [len] && pb.dtype(t) == tw {
                true => Ok(()),
                false => Err(bad(format!(
                    "{what} {:?} {:?} must be [{len}] {tw:?}",
                    pb.shape(t),
                    pb.dtype(t)
                ))),
            };
        if let Some(b) = self.bias {
            vector(b, "bias", sw[0])?;
        }
        match self.input {
            QueryInput::AsIs => {}
            QueryInput::Add(t) => {
                if pb.shape(t) != sx.as_slice() {
                    return Err(bad(format!("added {:?} must be x's shape", pb.shape(t))));
                }
            }
            QueryInput::Norm { gamma, beta, .. } => {
                vector(gamma, "gamma", sx[1])?;
                vector(beta, "beta", sx[1])?;
            }
        }
        Ok(vec![sx[0], sw[0]])
    }

    pub(super) fn defines(&self, pb: &PlanBuilder) -> Defines {
        Defines {
            add: match self.input {
                QueryInput::Add(t) => Some(pb.dtype(t)),
                _ => None,
            },
            norm: matches!(self.input, QueryInput::Norm { .. }),
            bias: self.bias.is_some(),
            weights: pb.dtype(self.w),
        }
    }

    /// The params after the split kernel's: K and the norm's epsilon (as its bits).
    pub(super) fn params(&self, pb: &PlanBuilder, x: TensorId) -> [u32; 2] {
        let eps = match self.input {
            QueryInput::Norm { eps, .. } => eps.to_bits(),
            _ => 0,
        };
        [pb.shape(x)[1] as u32, eps]
    }

    /// Bindings 7 to 11: w, the bias, the added tensor, gamma and beta.
    pub(super) fn binds(&self) -> [Bind; 5] {
        let (add, norm) = match self.input {
            QueryInput::AsIs => (None, None),
            QueryInput::Add(t) => (Some(t), None),
            QueryInput::Norm { gamma, beta, .. } => (None, Some((gamma, beta))),
        };
        [
            Bind::Read(self.w),
            self.bias.map_or(Bind::Unused, Bind::Read),
            add.map_or(Bind::Unused, Bind::Read),
            norm.map_or(Bind::Unused, |(g, _)| Bind::Read(g)),
            norm.map_or(Bind::Unused, |(_, b)| Bind::Read(b)),
        ]
    }
}

/// The variants the decoders run, for shader validation: f16 and f32 queries at the head
/// dims 16, 32 and 64, each way of reading x, with and without a bias and a mask.
pub(super) fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for hd in [16, 32, 64] {
        for q in [DType::F16, DType::F32] {
            let adds = [None, Some(DType::F16), Some(DType::F32)];
            for (add, norm) in adds.map(|a| (a, false)).into_iter().chain([(None, true)]) {
                for (bias, mask) in [(false, false), (true, true)] {
                    let t = super::Types {
                        q,
                        kv: q,
                        mask: DType::F16,
                    };
                    let d = Defines {
                        add,
                        norm,
                        bias,
                        weights: DType::F16,
                    };
                    let k = super::Kernel::Split;
                    v.push(super::source(k, hd, mask, t, false, Some(d)));
                }
            }
        }
    }
    v
}

#[cfg(test)]
#[path = "attention_proj_tests.rs"]
mod tests;
