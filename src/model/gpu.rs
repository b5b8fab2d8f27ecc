//! The GPU executor: the same network recorded into a plan, built once per config and
//! input size; a frame writes the inputs, encodes the dispatches and submits once.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use super::backend::{
    attention_apart, cast_then_linears, hidden_apart, layer_by_layer, linear_then_mlp,
    linear_then_norm, After, Backend, ConvSpec, MlpLayer, NormIn, QueryIn, Roped, SelfAttn,
};
pub use super::gpu_model::GpuModel;
#[path = "gpu_attention.rs"]
mod attend;
#[path = "gpu_linear.rs"]
mod linear;
pub use super::gpu_weights::GpuWeights;
use super::precision::Precision;
use super::weights::Weights;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, PlanBuilder, TensorId};
use crate::ops::activation::Activation;
use crate::ops::cosine::CosineOpt;
use crate::ops::d2nt::{self, Intrinsics, Version};
use crate::ops::deform_attn::{self, DeformAttn};
use crate::ops::elementwise::{binary, unary, Binary, Unary};
use crate::ops::gemm::{Epilogue, Variant};
use crate::ops::matmul::Prologue;
use crate::ops::preprocess::{self, NormalLayout};
use crate::ops::resize::{Mode, ResizeOpt};
use crate::ops::sinkhorn::Sinkhorn;
use crate::ops::{
    attn_rows, barycentric, conv2d, conv_transpose, cosine, group_norm, layer_norm, layout,
    mask_hide, matmul, mlp_rows, resize, rope, seg_map, sinkhorn, soft_union, softmax, tokens,
};
use crate::tensor::{DType, HostTensor};

/// Records the network into a [`PlanBuilder`]; weights are uploaded once, as f16,
/// into the [`GpuWeights`] it was given (a fresh one by default).
pub struct GpuBackend<'c, 'w> {
    pb: PlanBuilder<'c>,
    weights: &'w Weights,
    shared: Arc<GpuWeights>,
    uploaded: HashMap<String, TensorId>,
    /// The partial row statistics a GEMM left beside its output ([`matmul::matmul_with_stats`]).
    row_partials: HashMap<TensorId, TensorId>,
    inputs: Vec<(String, TensorId, HostTensor)>,
    dumps: BTreeMap<String, (TensorId, Vec<usize>)>,
    /// The dumps to record; `None`: every one the model makes.
    dump_only: Option<Vec<String>>,
    precision: Precision,
}

impl<'c, 'w> GpuBackend<'c, 'w> {
    pub fn new(ctx: &'c GpuContext, weights: &'w Weights) -> Self {
        GpuBackend {
            pb: PlanBuilder::new(ctx),
            weights,
            shared: GpuWeights::new(),
            uploaded: HashMap::new(),
            row_partials: HashMap::new(),
            inputs: Vec::new(),
            dumps: BTreeMap::new(),
            dump_only: None,
            precision: Precision::for_context(ctx),
        }
    }

    /// The GEMM core for operands `a` and `b` on this context.
    fn gemm_variant(&self, a: TensorId, b: TensorId) -> Variant {
        Variant::for_operands(self.pb.ctx(), self.pb.dtype(a), self.pb.dtype(b))
    }

    /// The rows of `x` as a GEMM operand: the product of every axis but the last.
    fn rows(&self, x: TensorId) -> usize {
        let s = self.pb.shape(x);
        s[..s.len() - 1].iter().product()
    }

    /// Takes the weights' device copies from `shared` (uploading what it lacks), for
    /// plans that share one copy. `shared` must only ever hold tensors of one file.
    pub fn with_weights(mut self, shared: &Arc<GpuWeights>) -> Self {
        self.shared = Arc::clone(shared);
        self
    }

    /// Records only the dumps `names`: the others are neither kept nor readable, so their
    /// memory is reused and work done only for them is dropped from the plan.
    pub fn dumping_only(mut self, names: &[&str]) -> Self {
        self.dump_only = Some(names.iter().map(|n| n.to_string()).collect());
        self
    }

    /// Records the network with the f32 steps `p` instead of [`Precision::for_context`].
    pub fn with_precision(mut self, p: Precision) -> Self {
        self.precision = p;
        self
    }

    /// Builds the plan; the inputs recorded so far become its first frame's inputs.
    pub fn finish(self) -> Result<GpuModel> {
        Ok(GpuModel {
            plan: self.pb.finish()?,
            inputs: self.inputs,
            dumps: self.dumps,
        })
    }
}

impl Backend for GpuBackend<'_, '_> {
    type T = TensorId;

    fn stage(&mut self, name: &str) {
        self.pb.set_stage(name);
    }

    fn precision(&self) -> Precision {
        self.precision
    }

    fn weight(&mut self, name: &str) -> Result<TensorId> {
        if let Some(&id) = self.uploaded.get(name) {
            return Ok(id);
        }
        let t = self.shared.get(self.pb.ctx(), self.weights, name)?;
        let id = self.pb.import(name, t);
        self.uploaded.insert(name.to_string(), id);
        Ok(id)
    }

    fn scalar(&mut self, name: &str) -> Result<f32> {
        self.weights.scalar(name)
    }

    fn host_weight(&mut self, name: &str) -> Result<HostTensor> {
        self.weights.get(name).cloned()
    }

    fn constant(&mut self, name: &str, value: &HostTensor, dtype: DType) -> Result<TensorId> {
        Ok(self.pb.constant(name, value, dtype))
    }

    fn input(&mut self, name: &str, value: &HostTensor, dtype: DType) -> Result<TensorId> {
        let id = self.pb.input(name, &value.shape, dtype);
        self.inputs.push((name.to_string(), id, value.clone()));
        Ok(id)
    }

    fn shape(&self, t: &TensorId) -> Vec<usize> {
        self.pb.shape(*t).to_vec()
    }

    fn dump_as(&mut self, name: &str, t: &TensorId, shape: &[usize]) -> Result<()> {
        if shape.iter().product::<usize>() != self.pb.shape(*t).iter().product::<usize>() {
            return Err(Error::Plan(format!(
                "dump `{name}`: {:?} cannot be viewed as {shape:?}",
                self.pb.shape(*t)
            )));
        }
        if self
            .dump_only
            .as_ref()
            .is_some_and(|o| !o.iter().any(|n| n == name))
        {
            return Ok(());
        }
        self.pb.keep(*t);
        if self
            .dumps
            .insert(name.to_string(), (*t, shape.to_vec()))
            .is_some()
        {
            return Err(Error::Plan(format!("dump `{name}` recorded twice")));
        }
        Ok(())
    }

    fn linear(
        &mut self,
        x: &TensorId,
        w: &TensorId,
        bias: Option<&TensorId>,
        act: Activation,
        residual: Option<&TensorId>,
        out: Option<DType>,
    ) -> Result<TensorId> {
        let a = (*x, Prologue::None, self.pb.dtype(*x));
        self.linear_matmul(a, *w, (bias, act, residual), out, None)
    }

    fn linear_normed(
        &mut self,
        x: &TensorId,
        w: &TensorId,
        bias: Option<&TensorId>,
        act: Activation,
        residual: Option<&TensorId>,
        (gamma, beta, eps): (&TensorId, &TensorId, f32),
    ) -> Result<TensorId> {
        let (m, n) = (self.rows(*x), self.pb.shape(*w)[0]);
        let variant = self.matmul_variant(*x, self.pb.dtype(*x), *w);
        if !matmul::out_norm_fits(self.pb.ctx(), variant, m, n) {
            return linear_then_norm(self, x, w, (bias, act, residual), (gamma, beta, eps));
        }
        let norm = matmul::OutNorm {
            gamma: *gamma,
            beta: *beta,
            eps,
        };
        let a = (*x, Prologue::None, self.pb.dtype(*x));
        self.linear_matmul(a, *w, (bias, act, residual), None, Some(norm))
    }

    fn linears(
        &mut self,
        x: &TensorId,
        add: Option<(&TensorId, usize)>,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
    ) -> Result<Vec<TensorId>> {
        self.linears_as(x, self.pb.dtype(*x), add, layers, out)
    }

    fn linears_as(
        &mut self,
        x: &TensorId,
        dtype: DType,
        add: Option<(&TensorId, usize)>,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
    ) -> Result<Vec<TensorId>> {
        // Only a narrowing cast changes what the GEMM reads.
        if dtype != DType::F32 && dtype != self.pb.dtype(*x) {
            return cast_then_linears(self, x, dtype, add, layers, out);
        }
        let prologue = add.map_or(Prologue::None, |(a, n)| Prologue::Add(*a, n));
        let out = Some(out.unwrap_or(dtype));
        Ok(self
            .stacked_linears((x, prologue, dtype), layers, out, None)?
            .0)
    }

    fn linears_roped(
        &mut self,
        x: &TensorId,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
        rope: Roped<'_, TensorId>,
    ) -> Result<Vec<TensorId>> {
        self.roped_linears((x, Prologue::None, self.pb.dtype(*x)), layers, out, rope)
    }

    fn normed_linears(
        &mut self,
        x: &TensorId,
        norm: NormIn<'_, TensorId>,
        layers: &[(String, Option<String>)],
        after: After<'_, TensorId>,
        out: Option<DType>,
    ) -> Result<Vec<TensorId>> {
        self.record_normed_linears(x, norm, layers, after, out)
    }

    fn mlp(
        &mut self,
        x: &TensorId,
        norm_in: Option<NormIn<'_, TensorId>>,
        layers: &[MlpLayer],
        residual: Option<&TensorId>,
        norm_out: Option<(&TensorId, &TensorId, f32)>,
    ) -> Result<TensorId> {
        match self.row_mlp(x, norm_in, layers, residual, norm_out)? {
            Some(mlp) => mlp_rows::mlp_rows(&mut self.pb, *x, &mlp),
            // It imports the same weights by name and finds them imported.
            None => layer_by_layer(self, x, norm_in, layers, residual, norm_out),
        }
    }

    fn linear_mlp(
        &mut self,
        (a, pre): (&TensorId, &(String, Option<String>)),
        x: &TensorId,
        norm_in: Option<NormIn<'_, TensorId>>,
        layers: &[MlpLayer],
    ) -> Result<TensorId> {
        match self.row_mlp_after(a, pre, x, norm_in, layers)? {
            Some(mlp) => mlp_rows::mlp_rows(&mut self.pb, *x, &mlp),
            None => linear_then_mlp(self, (a, pre), x, norm_in, layers),
        }
    }

    fn self_attention(&mut self, x: &TensorId, a: &SelfAttn<'_, TensorId>) -> Result<TensorId> {
        match self.attn_rows_block(*x, a)? {
            Some(block) => attn_rows::attn_rows(&mut self.pb, *x, &block),
            // It imports the same weights by name and finds them imported.
            None => attention_apart(self, x, a),
        }
    }

    fn matmul(&mut self, a: &TensorId, b: &TensorId) -> Result<TensorId> {
        let variant = self.matmul_variant(*a, self.pb.dtype(*a), *b);
        let opt = matmul::Matmul {
            variant,
            ..Default::default()
        };
        matmul::matmul(&mut self.pb, *a, *b, &opt)
    }

    fn layer_norm(
        &mut self,
        x: &TensorId,
        gamma: &TensorId,
        beta: &TensorId,
        eps: f32,
        out: Option<DType>,
    ) -> Result<TensorId> {
        layer_norm::layer_norm(&mut self.pb, *x, *gamma, *beta, eps, out)
    }

    fn swiglu_layer_norm(
        &mut self,
        x: &TensorId,
        gate: &TensorId,
        gamma: &TensorId,
        beta: &TensorId,
        eps: f32,
        out: Option<DType>,
    ) -> Result<TensorId> {
        let kernel = crate::ops::RowKernel::Auto;
        let gb = (*gamma, *beta);
        layer_norm::swiglu_layer_norm(&mut self.pb, *x, *gate, gb, eps, out, kernel)
    }

    fn attention(
        &mut self,
        q: &TensorId,
        k: &TensorId,
        v: &TensorId,
        heads: usize,
        scale: f32,
        mask: Option<&TensorId>,
    ) -> Result<TensorId> {
        self.record_attention((q, k, v), heads, scale, mask)
    }

    fn projected_attention(
        &mut self,
        x: &TensorId,
        input: QueryIn<'_, TensorId>,
        q_layer: &(String, Option<String>),
        kv: (&TensorId, &TensorId),
        heads: usize,
        mask: Option<&TensorId>,
    ) -> Result<TensorId> {
        self.record_projected_attention((x, input), q_layer, kv, heads, mask)
    }

    fn group_norm(
        &mut self,
        x: &TensorId,
        gamma: &TensorId,
        beta: &TensorId,
        groups: usize,
        eps: f32,
        act: Activation,
    ) -> Result<TensorId> {
        group_norm::group_norm(&mut self.pb, *x, *gamma, *beta, groups, eps, act)
    }

    fn deform_attn(
        &mut self,
        value: &TensorId,
        offsets: &TensorId,
        logits: &TensorId,
        refs: &TensorId,
        opt: &DeformAttn,
    ) -> Result<TensorId> {
        deform_attn::deform_attn(&mut self.pb, *value, *offsets, *logits, *refs, opt)
    }

    fn deform_sample(
        &mut self,
        (query, pos): (&TensorId, &TensorId),
        layers: &[(String, Option<String>); 3],
        refs: &TensorId,
        opt: &DeformAttn,
    ) -> Result<TensorId> {
        self.deform_packed((*query, *pos), layers, *refs, opt)
    }

    fn seg_map(&mut self, cls: &TensorId, mask: &TensorId) -> Result<TensorId> {
        seg_map::seg_map(&mut self.pb, *cls, *mask)
    }

    fn preprocess_rgb(
        &mut self,
        x: &TensorId,
        size: usize,
        mean: [f32; 3],
        std: [f32; 3],
    ) -> Result<TensorId> {
        preprocess::rgb(&mut self.pb, *x, size, mean, std)
    }

    fn preprocess_normal(
        &mut self,
        x: &TensorId,
        size: usize,
        layout: NormalLayout,
    ) -> Result<TensorId> {
        preprocess::normal(&mut self.pb, *x, size, layout)
    }

    fn d2nt(&mut self, depth: &TensorId, k: &Intrinsics, version: Version) -> Result<TensorId> {
        d2nt::d2nt(&mut self.pb, *depth, k, version)
    }

    fn rope(
        &mut self,
        x: &TensorId,
        cos: &TensorId,
        sin: &TensorId,
        heads: usize,
        start: usize,
    ) -> Result<TensorId> {
        rope::rope(&mut self.pb, *x, *cos, *sin, heads, start)
    }

    fn ropes(
        &mut self,
        xs: &[&TensorId],
        cos: &TensorId,
        sin: &TensorId,
        heads: usize,
        start: usize,
    ) -> Result<Vec<TensorId>> {
        let ids: Vec<TensorId> = xs.iter().map(|&&x| x).collect();
        rope::rope_many(&mut self.pb, &ids, *cos, *sin, heads, start)
    }

    fn unary(&mut self, x: &TensorId, op: Unary) -> Result<TensorId> {
        let dtype = self.pb.dtype(*x);
        unary(&mut self.pb, *x, op, dtype)
    }

    fn cast(&mut self, x: &TensorId, dtype: DType) -> Result<TensorId> {
        if self.pb.dtype(*x) == dtype {
            return Ok(*x);
        }
        unary(&mut self.pb, *x, Unary::Cast, dtype)
    }

    fn binary(&mut self, a: &TensorId, b: &TensorId, op: Binary) -> Result<TensorId> {
        binary(&mut self.pb, *a, *b, op)
    }

    fn conv2d(
        &mut self,
        x: &TensorId,
        w: &TensorId,
        bias: Option<&TensorId>,
        spec: ConvSpec,
    ) -> Result<TensorId> {
        let epilogue = Epilogue {
            bias: bias.copied(),
            act: spec.act,
            residual: None,
        };
        let opt = conv2d::Conv2d {
            stride: spec.stride,
            pad: spec.pad,
            epilogue,
            out_tokens: spec.out_tokens,
            out: spec.out,
            variant: self.gemm_variant(*x, *w),
        };
        conv2d::conv2d(&mut self.pb, *x, *w, &opt)
    }

    fn conv_transpose(
        &mut self,
        x: &TensorId,
        w: &TensorId,
        bias: Option<&TensorId>,
        act: Activation,
    ) -> Result<TensorId> {
        let epilogue = Epilogue {
            bias: bias.copied(),
            act,
            residual: None,
        };
        let variant = self.gemm_variant(*x, *w);
        conv_transpose::conv_transpose(&mut self.pb, *x, *w, &epilogue, variant)
    }

    fn cosine(&mut self, x: &TensorId, v: &TensorId) -> Result<TensorId> {
        cosine::cosine(&mut self.pb, *x, *v)
    }

    fn cosine_to(&mut self, x: &TensorId, v: &TensorId, opt: CosineOpt) -> Result<TensorId> {
        cosine::cosine_to(&mut self.pb, *x, *v, opt)
    }

    fn cosine_pair(&mut self, x: [&TensorId; 2], v: &TensorId, opt: CosineOpt) -> Result<TensorId> {
        cosine::cosine_pair(&mut self.pb, [*x[0], *x[1]], *v, opt)
    }

    fn softmax(&mut self, x: &TensorId, scale: f32) -> Result<TensorId> {
        softmax::softmax(&mut self.pb, *x, scale, DType::F32)
    }

    fn resize(&mut self, x: &TensorId, size: (usize, usize), mode: Mode) -> Result<TensorId> {
        let dtype = self.pb.dtype(*x);
        resize::resize(&mut self.pb, *x, size, mode, dtype)
    }

    fn resize_to(
        &mut self,
        x: &TensorId,
        size: (usize, usize),
        mode: Mode,
        opt: ResizeOpt,
    ) -> Result<TensorId> {
        let dtype = self.pb.dtype(*x);
        resize::resize_to(&mut self.pb, *x, size, mode, dtype, opt)
    }

    fn hidden_keys(
        &mut self,
        name: &str,
        logits: &TensorId,
        (embed, features): (&TensorId, &TensorId),
        size: (usize, usize),
    ) -> Result<TensorId> {
        let f32s = [logits, embed, features]
            .iter()
            .all(|&&t| self.pb.dtype(t) == DType::F32);
        match f32s && self.precision.mask_resize && self.rows(*embed) <= mask_hide::MAX_QUERIES {
            true => mask_hide::mask_hide(&mut self.pb, *embed, *features, size),
            false => hidden_apart(self, name, logits, size),
        }
    }

    fn sinkhorn(&mut self, cost: &TensorId, nu: &TensorId, opt: &Sinkhorn) -> Result<TensorId> {
        Ok(sinkhorn::sinkhorn(&mut self.pb, *cost, *nu, opt)?.0)
    }

    fn barycentric(
        &mut self,
        plans: &[&TensorId],
        t: &TensorId,
        out_chw: bool,
        out: DType,
    ) -> Result<TensorId> {
        let ids: Vec<TensorId> = plans.iter().map(|&&p| p).collect();
        barycentric::barycentric(&mut self.pb, &ids, *t, out_chw, out)
    }

    fn soft_union(&mut self, maps: &TensorId, temperature: f32) -> Result<TensorId> {
        soft_union::soft_union_maps(&mut self.pb, *maps, temperature)
    }

    fn tokens(
        &mut self,
        cls: &TensorId,
        patches: &TensorId,
        pos: &TensorId,
        out: DType,
    ) -> Result<TensorId> {
        tokens::tokens(&mut self.pb, *cls, *patches, *pos, out)
    }

    fn concat_rows(&mut self, parts: &[&TensorId]) -> Result<TensorId> {
        let ids: Vec<TensorId> = parts.iter().map(|&&p| p).collect();
        layout::concat_rows(&mut self.pb, &ids)
    }

    fn concat_tokens(&mut self, maps: &[&TensorId]) -> Result<TensorId> {
        let ids: Vec<TensorId> = maps.iter().map(|&&m| m).collect();
        layout::concat_tokens(&mut self.pb, &ids)
    }

    fn slice_rows(&mut self, x: &TensorId, start: usize, count: usize) -> Result<TensorId> {
        layout::slice_rows(&mut self.pb, *x, start, count)
    }

    fn transpose(&mut self, x: &TensorId, out_shape: &[usize]) -> Result<TensorId> {
        layout::transpose(&mut self.pb, *x, out_shape)
    }

    fn reshape(&mut self, x: &TensorId, shape: &[usize]) -> Result<TensorId> {
        layout::reshape(&mut self.pb, *x, shape)
    }
}
