//! The GPU executor's attentions (`Backend::attention` and
//! `Backend::projected_attention`, gpu.rs): many queries leave their output rows'
//! statistics for the GEMM that normalises them, and a decoder's few queries are
//! projected inside the split kernel where that gives the GEMM's bits.

use super::GpuBackend;
use crate::error::Result;
use crate::gpu::TensorId;
use crate::model::backend::{head_scale, layer_weights, projected_apart, QueryIn};
use crate::ops::attention::{self, Attention, Kernel, QueryInput, QueryProj};
use crate::ops::gemm::Variant;
use crate::ops::matmul;

impl GpuBackend<'_, '_> {
    /// [`crate::model::backend::Backend::attention`].
    pub(super) fn record_attention(
        &mut self,
        (q, k, v): (&TensorId, &TensorId, &TensorId),
        heads: usize,
        scale: f32,
        mask: Option<&TensorId>,
    ) -> Result<TensorId> {
        let opt = Attention {
            heads,
            scale,
            mask: mask.copied(),
            kernel: Kernel::Auto,
        };
        // Many queries (EVA02's, which inner_attn_ln reads) leave their rows' statistics
        // where the kernel can, for the GEMM that normalises the output as it reads it.
        let nq = self.rows(*q);
        let head_dim = self.pb.shape(*q)[1] / heads.max(1);
        if !matmul::norm_pays(nq)
            && matmul::partials_fit(self.pb.ctx())
            && attention::stats_fit(&self.pb, opt.kernel, (nq, self.rows(*k)), head_dim)
        {
            let (o, stats) = attention::attention_with_stats(&mut self.pb, *q, *k, *v, &opt)?;
            self.row_partials.insert(o, stats);
            return Ok(o);
        }
        attention::attention(&mut self.pb, *q, *k, *v, &opt)
    }

    /// [`crate::model::backend::Backend::projected_attention`]: the queries' Linear in the
    /// split kernel ([`attention::projected_attention`]) where their GEMM would run on the
    /// plain core, with x as it is, plus a tensor, or LayerNorm-ed in the GEMM's prologue
    /// from x's own rows (few rows without statistics left beside them, as
    /// `record_normed_linears` decides), read as x's dtype; else the two apart.
    pub(super) fn record_projected_attention(
        &mut self,
        (x, input): (&TensorId, QueryIn<'_, TensorId>),
        q_layer: &(String, Option<String>),
        (k, v): (&TensorId, &TensorId),
        heads: usize,
        mask: Option<&TensorId>,
    ) -> Result<TensorId> {
        let (w, bias) = layer_weights(self, &q_layer.0, q_layer.1.as_deref())?;
        let (nq, dtype) = (self.rows(*x), self.pb.dtype(*x));
        let ctx = self.pb.ctx();
        let in_kernel = match input {
            QueryIn::AsIs => Some(QueryInput::AsIs),
            QueryIn::Add(a) => Some(QueryInput::Add(*a)),
            QueryIn::Norm(n) => (n.gate.is_none()
                && n.out.is_none_or(|o| o == dtype)
                && matmul::norm_fits(ctx)
                && matmul::norm_pays(nq)
                && !self.row_partials.contains_key(x))
            .then_some(QueryInput::Norm {
                gamma: *n.gamma,
                beta: *n.beta,
                eps: n.eps,
            }),
        };
        let fits = nq <= attention::SPLIT_MAX_QUERIES
            && attention::projected_fits(ctx)
            && self.matmul_variant(*x, dtype, w) == Variant::Plain;
        match in_kernel.filter(|_| fits) {
            Some(input) => {
                let proj = QueryProj { w, bias, input };
                let opt = Attention {
                    heads,
                    scale: head_scale(self.pb.shape(w)[0], heads),
                    mask: mask.copied(),
                    kernel: Kernel::Auto,
                };
                attention::projected_attention(&mut self.pb, *x, &proj, [*k, *v], &opt)
            }
            None => projected_apart(self, (x, input), q_layer, (k, v), heads, mask),
        }
    }
}
