//! The interface the network is written against, once, and run by two executors: the
//! CPU reference ([`super::cpu::CpuBackend`], eager f32) and the GPU plan
//! ([`super::gpu::GpuBackend`], recorded dispatches). Model code holds no wgpu types.

use super::precision::Precision;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::cosine::CosineOpt;
use crate::ops::d2nt::{Intrinsics, Version};
use crate::ops::deform_attn::DeformAttn;
use crate::ops::elementwise::{Binary, Unary};
use crate::ops::preprocess::NormalLayout;
use crate::ops::resize::{Mode, ResizeOpt};
use crate::ops::sinkhorn::Sinkhorn;
use crate::tensor::{DType, HostTensor};

#[path = "backend_parts.rs"]
mod parts;
pub(crate) use parts::{
    attention_apart, cast_then_linears, deform_apart, head_scale, hidden_apart, layer_by_layer,
    layer_weights, linear_then_mlp, linear_then_norm, norm_first, one_layer, projected_apart,
    rope_first,
};

/// The rotary embedding of [`Backend::linears_roped`]: the first `planes` outputs, with
/// the tables and token range of [`Backend::rope`].
#[derive(Clone, Copy, Debug)]
pub struct Roped<'a, T> {
    pub planes: usize,
    pub cos: &'a T,
    pub sin: &'a T,
    pub heads: usize,
    pub start: usize,
}

/// The LayerNorm [`Backend::normed_linears`] applies to its input first: over the last
/// axis with `gamma`, `beta` and `eps`, of `silu(x) * gate` (SwiGLU) where `gate` is
/// given. `out`: the norm's output dtype on the GPU where the norm is written out rather
/// than fused (else `x`'s); it is also the dtype the GEMM core is chosen for.
#[derive(Debug)]
pub struct NormIn<'a, T> {
    pub gamma: &'a T,
    pub beta: &'a T,
    pub eps: f32,
    pub gate: Option<&'a T>,
    pub out: Option<DType>,
}

// Copy whatever `T` is: it only borrows.
impl<T> Clone for NormIn<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for NormIn<'_, T> {}

/// How the queries' Linear layer of [`Backend::projected_attention`] reads its input: as
/// it is, plus a tensor of its shape (a position embedding), or LayerNorm-ed.
#[derive(Debug)]
pub enum QueryIn<'a, T> {
    AsIs,
    Add(&'a T),
    Norm(NormIn<'a, T>),
}

// Copy whatever `T` is: it only borrows.
impl<T> Clone for QueryIn<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for QueryIn<'_, T> {}

/// The Linear layers [`Backend::normed_linears`] runs on the normalised input.
#[derive(Clone, Copy, Debug)]
pub enum After<'a, T> {
    /// [`Backend::linears`]: no embedding, activation or residual.
    Linears,
    /// [`Backend::linears_roped`].
    Roped(Roped<'a, T>),
    /// One layer as [`Backend::linear`], with its activation and residual.
    Linear {
        act: Activation,
        residual: Option<&'a T>,
    },
}

/// One layer of [`Backend::mlp`]: its weight's and optional bias's names, and its
/// activation.
pub type MlpLayer = (String, Option<String>, Activation);

/// The self-attention block [`Backend::self_attention`] runs on `x` [M, W]:
/// `u = x`, or the layer [`SelfAttn::pre`] of x; `z = norm_out(u + out(attention(q, k,
/// v)))`, where q, k and v are the layers `qkv` (names as [`Backend::linears`]) of
/// `norm_in(u)`, q's and k's of it plus `pos`; then `z`, or [`SelfAttn::ffn`] of it.
#[derive(Debug)]
pub struct SelfAttn<'a, T> {
    /// A Linear layer before the block: a post-norm decoder's cross-attention output
    /// projection (the mask decoder's).
    pub pre: Option<PreLinear<'a, T>>,
    /// A pre-norm block's norm (the context decoders'); not with `pos`.
    pub norm_in: Option<NormIn<'a, T>>,
    /// The queries' position embedding (the mask decoder's); not with `norm_in`.
    pub pos: Option<&'a T>,
    pub qkv: [(String, Option<String>); 3],
    pub heads: usize,
    pub scale: f32,
    pub out: (String, Option<String>),
    /// A post-norm block's norm `(gamma, beta, eps)` (the mask decoder's).
    pub norm_out: Option<(&'a T, &'a T, f32)>,
    /// The FFN after the block (the mask decoder's).
    pub ffn: Option<FfnAfter<'a, T>>,
}

/// [`SelfAttn::ffn`]: two layers on the block's output, which is their residual, then the
/// norm `(gamma, beta, eps)`.
#[derive(Debug)]
pub struct FfnAfter<'a, T> {
    pub layers: [MlpLayer; 2],
    pub norm: (&'a T, &'a T, f32),
}

/// [`SelfAttn::pre`]: `norm(x @ w^T + b + residual)`, the layer's weight and bias names.
#[derive(Debug)]
pub struct PreLinear<'a, T> {
    pub layer: (String, Option<String>),
    pub residual: &'a T,
    pub norm: (&'a T, &'a T, f32),
}

/// Options of a convolution through the backend.
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec {
    pub stride: usize,
    pub pad: usize,
    pub act: Activation,
    /// Write token-major [Ho*Wo, Cout] instead of [Cout, Ho, Wo].
    pub out_tokens: bool,
    /// Output dtype on the GPU; `None` keeps the input's.
    pub out: Option<DType>,
}

/// One op per method; shapes and layouts are those of the op files in `crate::ops`.
/// Dtypes matter only on the GPU: weights are f16, `constant`s and the outputs of
/// `cosine`, `softmax`, `sinkhorn` and `soft_union` are f32, others keep their input's.
pub trait Backend {
    /// A tensor of this executor: host data, or a tensor id in a plan.
    type T: Clone;

    /// Names the model stage of the ops recorded from now on (for GPU profiles).
    fn stage(&mut self, _name: &str) {}
    /// Which steps compute in f32 ([`Precision`]; only the GPU plan has f16 to leave out).
    fn precision(&self) -> Precision {
        Precision::F32
    }
    /// The logits that the threshold decision on the dump `name` (`dec.{i}.mask`, which
    /// keys the next decoder layer hides) is made on: `x` itself, except where the CPU
    /// reference is told to decide as another run did ([`super::cpu::CpuBackend::deciding_as`]).
    fn decision_logits(&mut self, _name: &str, x: &Self::T) -> Result<Self::T> {
        Ok(x.clone())
    }
    /// The weight named `name` (the engine's name), an error if absent.
    fn weight(&mut self, name: &str) -> Result<Self::T>;
    /// A scalar weight (a temperature), read on the host at build time.
    fn scalar(&mut self, name: &str) -> Result<f32>;
    /// A weight's values on the host at build time, for constants the model folds from
    /// it (an embedding added to a fixed table).
    fn host_weight(&mut self, name: &str) -> Result<HostTensor>;
    /// A constant computed by the model itself (RoPE tables, position embeddings), stored
    /// as `dtype` on the GPU (a table the network reads in f16 is rounded once, on
    /// upload, rather than cast every frame); the CPU reference keeps f32.
    fn constant(&mut self, name: &str, value: &HostTensor, dtype: DType) -> Result<Self::T>;
    /// A per-frame input, stored as `dtype` on the GPU.
    fn input(&mut self, name: &str, value: &HostTensor, dtype: DType) -> Result<Self::T>;
    fn shape(&self, t: &Self::T) -> Vec<usize>;
    /// Records `t` under `name` for the intermediate dump, reshaped to `shape`.
    fn dump_as(&mut self, name: &str, t: &Self::T, shape: &[usize]) -> Result<()>;
    /// Records `t` under `name` with its own shape.
    fn dump(&mut self, name: &str, t: &Self::T) -> Result<()> {
        let shape = self.shape(t);
        self.dump_as(name, t, &shape)
    }

    /// `act(x @ w^T + bias) + residual`, `w` in Linear layout [N, K]; on the GPU the output
    /// is `out`, else the residual's dtype where there is one (an f32 residual stream stays
    /// f32), else `x`'s.
    fn linear(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        act: Activation,
        residual: Option<&Self::T>,
        out: Option<DType>,
    ) -> Result<Self::T>;
    /// Linear layers of one input, `x' @ w^T + b` for each pair of weight and optional
    /// bias names, no activation or residual; on the GPU the outputs are `out`, else
    /// `x`'s dtype. `add`: `(a, n)`, a position embedding of `x`'s shape that the first
    /// `n` layers read added (`x' = x + a`, the others `x' = x`), or none. The GPU plan
    /// adds it as the GEMM reads `x` and runs layers of one shape as one GEMM
    /// ([`crate::ops::matmul::linear_planes`]); by default they run one by one.
    fn linears(
        &mut self,
        x: &Self::T,
        add: Option<(&Self::T, usize)>,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
    ) -> Result<Vec<Self::T>> {
        let (sum, added) = match add {
            Some((a, n)) => (self.binary(x, a, Binary::Add)?, n),
            None => (x.clone(), 0),
        };
        layers
            .iter()
            .enumerate()
            .map(|(i, (w, b))| {
                let (w, b) = layer_weights(self, w, b.as_deref())?;
                let input = if i < added { &sum } else { x };
                self.linear(input, &w, b.as_ref(), Activation::None, None, out)
            })
            .collect()
    }
    /// [`Backend::linear`] (output dtype as there with no `out`), then the LayerNorm
    /// `(gamma, beta, eps)` of its output: a post-norm block's residual branch and its
    /// norm. The GPU plan normalises in the GEMM's dispatch on the tiled cores, and on the
    /// others where the rows are few ([`crate::ops::matmul::OutNorm`]).
    fn linear_normed(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        act: Activation,
        residual: Option<&Self::T>,
        norm: (&Self::T, &Self::T, f32),
    ) -> Result<Self::T> {
        linear_then_norm(self, x, w, (bias, act, residual), norm)
    }
    /// A chain of Linear layers on `x` ([`MlpLayer`]s), the first reading `norm_in` of
    /// `x`, the last adding `residual` and followed by the LayerNorm `norm_out`
    /// `(gamma, beta, eps)`: the decoders' MLPs and FFNs. Each output (on the GPU) is of
    /// the dtype [`Backend::normed_linears`] and [`Backend::linear`] would write. The GPU
    /// plan runs few rows as one dispatch ([`crate::ops::mlp_rows`]); by default the
    /// layers run one by one.
    fn mlp(
        &mut self,
        x: &Self::T,
        norm_in: Option<NormIn<'_, Self::T>>,
        layers: &[MlpLayer],
        residual: Option<&Self::T>,
        norm_out: Option<(&Self::T, &Self::T, f32)>,
    ) -> Result<Self::T> {
        layer_by_layer(self, x, norm_in, layers, residual, norm_out)
    }
    /// `h + mlp(norm_in(h))` with `h = x + pre(a)`, `pre` a Linear layer's weight and
    /// bias names: a pre-norm block's residual Linear (the context decoders' cross-attention
    /// output projection) and the MLP after it, [`Backend::linear`] then [`Backend::mlp`]
    /// with h its residual (so h and the output are of x's dtype on the GPU). The GPU plan
    /// runs few rows as one dispatch ([`crate::ops::mlp_rows::RowMlp::pre`]).
    fn linear_mlp(
        &mut self,
        (a, pre): (&Self::T, &(String, Option<String>)),
        x: &Self::T,
        norm_in: Option<NormIn<'_, Self::T>>,
        layers: &[MlpLayer],
    ) -> Result<Self::T> {
        linear_then_mlp(self, (a, pre), x, norm_in, layers)
    }
    /// The self-attention block `a` of `x` (see [`SelfAttn`]): the decoders' self-attention
    /// among their queries. The GPU plan runs few rows as one dispatch
    /// ([`crate::ops::attn_rows`]); by default it runs as its parts (`attention_apart`).
    fn self_attention(&mut self, x: &Self::T, a: &SelfAttn<'_, Self::T>) -> Result<Self::T> {
        attention_apart(self, x, a)
    }
    /// `a @ b`, `b` [K, N].
    fn matmul(&mut self, a: &Self::T, b: &Self::T) -> Result<Self::T>;
    /// LayerNorm over the last axis; the output is `out` (on the GPU), or `x`'s dtype.
    fn layer_norm(
        &mut self,
        x: &Self::T,
        gamma: &Self::T,
        beta: &Self::T,
        eps: f32,
        out: Option<DType>,
    ) -> Result<Self::T>;
    /// [`Backend::layer_norm`] of `silu(x) * gate` (SwiGLU), which the GPU plan computes
    /// as the norm reads its rows.
    fn swiglu_layer_norm(
        &mut self,
        x: &Self::T,
        gate: &Self::T,
        gamma: &Self::T,
        beta: &Self::T,
        eps: f32,
        out: Option<DType>,
    ) -> Result<Self::T> {
        let g = self.binary(x, gate, Binary::SwiGlu)?;
        self.layer_norm(&g, gamma, beta, eps, out)
    }
    /// Fused multi-head attention; `scale` multiplies q . k. `mask` [Nq, Nk]: 1 hides a
    /// key (a query with every key hidden attends to all), shared by the heads.
    fn attention(
        &mut self,
        q: &Self::T,
        k: &Self::T,
        v: &Self::T,
        heads: usize,
        scale: f32,
        mask: Option<&Self::T>,
    ) -> Result<Self::T>;
    /// [`Backend::attention`] of `q_layer(x')` (names as [`Backend::linears`]), x' the
    /// queries' input `x` read as `input` says, at scale head_dim^-0.5: a decoder's
    /// cross-attention of its few queries. The queries are what [`Backend::linears`] (or
    /// [`Backend::normed_linears`]) writes; the GPU plan computes them in the attention's
    /// dispatch where that is the plain GEMM core's arithmetic
    /// ([`crate::ops::attention::projected_attention`]).
    fn projected_attention(
        &mut self,
        x: &Self::T,
        input: QueryIn<'_, Self::T>,
        q_layer: &(String, Option<String>),
        kv: (&Self::T, &Self::T),
        heads: usize,
        mask: Option<&Self::T>,
    ) -> Result<Self::T> {
        projected_apart(self, (x, input), q_layer, kv, heads, mask)
    }
    /// `act(GroupNorm(groups)(x))` of a [C, H, W] map.
    fn group_norm(
        &mut self,
        x: &Self::T,
        gamma: &Self::T,
        beta: &Self::T,
        groups: usize,
        eps: f32,
        act: Activation,
    ) -> Result<Self::T>;
    /// Multi-scale deformable attention, layouts of [`crate::ops::deform_attn`].
    fn deform_attn(
        &mut self,
        value: &Self::T,
        offsets: &Self::T,
        logits: &Self::T,
        refs: &Self::T,
        opt: &DeformAttn,
    ) -> Result<Self::T>;
    /// MSDeformAttn's core from its query, whose tokens are the value's: the value is the
    /// Linear layer `layers[0]` of `query`, the offsets and the attention logits the
    /// layers `layers[1]` and `layers[2]` of `query + pos` (weight and bias names), then
    /// [`Backend::deform_attn`] at `refs`. The GPU plan runs the three layers as one GEMM
    /// that adds `pos` for the last two's columns only, and the kernel reads its packed
    /// output in place; by default [`Backend::linear`] and [`Backend::linears`], then the
    /// op.
    fn deform_sample(
        &mut self,
        (query, pos): (&Self::T, &Self::T),
        layers: &[(String, Option<String>); 3],
        refs: &Self::T,
        opt: &DeformAttn,
    ) -> Result<Self::T> {
        deform_apart(self, (query, pos), layers, refs, opt)
    }
    /// `softmax(cls)[:, :C] . sigmoid(mask)`: [Q, C+1] x [Q, H, W] -> [C, H, W] f32.
    fn seg_map(&mut self, cls: &Self::T, mask: &Self::T) -> Result<Self::T>;
    /// The RGB input from a frame [H0, W0, 3] (0..255), see [`crate::ops::preprocess`].
    fn preprocess_rgb(
        &mut self,
        x: &Self::T,
        size: usize,
        mean: [f32; 3],
        std: [f32; 3],
    ) -> Result<Self::T>;
    /// The normal input from a 16-bit PNG or a D2NT map, see [`crate::ops::preprocess`].
    fn preprocess_normal(
        &mut self,
        x: &Self::T,
        size: usize,
        layout: NormalLayout,
    ) -> Result<Self::T>;
    /// D2NT of a depth map [H, W] f32, see [`crate::ops::d2nt`].
    fn d2nt(&mut self, depth: &Self::T, k: &Intrinsics, version: Version) -> Result<Self::T>;
    /// EVA02 RoPE on tokens `start..start + cos rows`.
    fn rope(
        &mut self,
        x: &Self::T,
        cos: &Self::T,
        sin: &Self::T,
        heads: usize,
        start: usize,
    ) -> Result<Self::T>;
    /// [`Backend::rope`] of several tensors of one shape (q and k) with the same tables;
    /// the GPU plan rotates the planes of one [`Backend::linears`] in one dispatch.
    fn ropes(
        &mut self,
        xs: &[&Self::T],
        cos: &Self::T,
        sin: &Self::T,
        heads: usize,
        start: usize,
    ) -> Result<Vec<Self::T>> {
        xs.iter()
            .map(|x| self.rope(x, cos, sin, heads, start))
            .collect()
    }
    /// [`Backend::linears`] of `x` cast to `dtype` (the context decoders' f16 memory for
    /// their f32 text side): by default the cast, then the layers. Every GEMM core reads A
    /// in f32, so where the cast only widens, the GPU plan records no cast: its GEMM reads
    /// `x` as it is, with the core and the output dtype it would take for the cast's
    /// output.
    fn linears_as(
        &mut self,
        x: &Self::T,
        dtype: DType,
        add: Option<(&Self::T, usize)>,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
    ) -> Result<Vec<Self::T>> {
        cast_then_linears(self, x, dtype, add, layers, out)
    }
    /// [`Backend::linears`] of `x` (no position embedding), then [`Backend::ropes`] of the
    /// first `rope.planes` outputs (EVA02's q and k of q, k, v); the GPU plan rotates in
    /// the GEMM's epilogue where its core has each column's partner, one dispatch.
    fn linears_roped(
        &mut self,
        x: &Self::T,
        layers: &[(String, Option<String>)],
        out: Option<DType>,
        rope: Roped<'_, Self::T>,
    ) -> Result<Vec<Self::T>> {
        let outs = self.linears(x, None, layers, out)?;
        rope_first(self, outs, rope)
    }
    /// `after`'s Linear layers (outputs `out` on the GPU, as there) of `norm` applied to
    /// `x`: the pre-norm blocks' norm feeding q, k, v, the MLP or a projection. The GPU
    /// plan normalises the rows as the GEMM reads them where it can
    /// ([`crate::ops::matmul::RowNorm`]), so the norm's output never goes to memory.
    fn normed_linears(
        &mut self,
        x: &Self::T,
        norm: NormIn<'_, Self::T>,
        layers: &[(String, Option<String>)],
        after: After<'_, Self::T>,
        out: Option<DType>,
    ) -> Result<Vec<Self::T>> {
        norm_first(self, x, norm, layers, after, out)
    }
    fn unary(&mut self, x: &Self::T, op: Unary) -> Result<Self::T>;
    fn cast(&mut self, x: &Self::T, dtype: DType) -> Result<Self::T>;
    fn binary(&mut self, a: &Self::T, b: &Self::T, op: Binary) -> Result<Self::T>;
    fn conv2d(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        spec: ConvSpec,
    ) -> Result<Self::T>;
    /// Kernel = stride transposed convolution, `w` [Cin, Cout, s, s].
    fn conv_transpose(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        act: Activation,
    ) -> Result<Self::T>;
    /// Row-wise cosine against a few vectors: [rows, dim] x [n, dim] -> [rows, n] f32.
    fn cosine(&mut self, x: &Self::T, v: &Self::T) -> Result<Self::T>;
    /// [`Backend::cosine`] of `x` read as `opt` says (a [dim, rows] map's pixels) with
    /// `opt.then` or its softmax applied, written as `opt` says (one map per vector): the
    /// GPU plan does it in one dispatch; by default a transpose, the cosine, the unary
    /// op or the softmax, and a transpose.
    fn cosine_to(&mut self, x: &Self::T, v: &Self::T, opt: CosineOpt) -> Result<Self::T> {
        let x = match opt.channels_first {
            true => {
                let s = self.shape(x);
                self.transpose(x, &[s[1], s[0]])?
            }
            false => x.clone(),
        };
        let mut y = self.cosine(&x, v)?;
        if let Some(op) = opt.then {
            y = self.unary(&y, op)?;
        }
        if let Some(s) = opt.softmax {
            y = self.softmax(&y, s)?;
        }
        match opt.out_maps {
            true => {
                let s = self.shape(&y);
                self.transpose(&y, &[s[1], s[0]])
            }
            false => Ok(y),
        }
    }
    /// [`Backend::cosine_to`] of both `x` (of one shape) against `v`, the first's output
    /// then the second's ([2 rows, nv], or [2 nv, rows] as maps): the GPU plan does it in
    /// one dispatch; by default one each, then a concatenation.
    fn cosine_pair(&mut self, x: [&Self::T; 2], v: &Self::T, opt: CosineOpt) -> Result<Self::T> {
        let a = self.cosine_to(x[0], v, opt)?;
        let b = self.cosine_to(x[1], v, opt)?;
        self.concat_rows(&[&a, &b])
    }
    /// softmax(x * scale) over the last axis, f32.
    fn softmax(&mut self, x: &Self::T, scale: f32) -> Result<Self::T>;
    fn resize(&mut self, x: &Self::T, size: (usize, usize), mode: Mode) -> Result<Self::T>;
    /// [`Backend::resize`] then `opt.then` and, with `opt.tokens`, a transpose to
    /// [Ho Wo, C]: the GPU plan does it in one dispatch; by default one op each.
    fn resize_to(
        &mut self,
        x: &Self::T,
        size: (usize, usize),
        mode: Mode,
        opt: ResizeOpt,
    ) -> Result<Self::T> {
        let mut y = self.resize(x, size, mode)?;
        if let Some(op) = opt.then {
            y = self.unary(&y, op)?;
        }
        match opt.tokens {
            true => {
                let c = self.shape(&y)[0];
                self.transpose(&y, &[size.0 * size.1, c])
            }
            false => Ok(y),
        }
    }
    /// The keys a decoder layer hides at the next level, [Q, Ho * Wo]: 1 where
    /// sigmoid(resize(`logits`)) < 0.5, with `logits` [Q, H, W] the mask logits of
    /// `name` (`dec.{i}.mask`), `embed` [Q, K] @ `features` [K, H, W]. By default the
    /// logits' decision values ([`Backend::decision_logits`]) resized in
    /// [`Precision::mask_resize`]'s dtype, then thresholded; the GPU plan computes the
    /// resized logits from `embed` and `features` where all three are f32
    /// ([`crate::ops::mask_hide`]), and the full-size logits are then not read.
    fn hidden_keys(
        &mut self,
        name: &str,
        logits: &Self::T,
        _operands: (&Self::T, &Self::T),
        size: (usize, usize),
    ) -> Result<Self::T> {
        hidden_apart(self, name, logits, size)
    }
    /// OT's plans ([`crate::ops::sinkhorn`]): `cost` [N, M], or a batch [B, N, M] of
    /// problems sharing `nu`, solved in one dispatch on the GPU.
    fn sinkhorn(&mut self, cost: &Self::T, nu: &Self::T, opt: &Sinkhorn) -> Result<Self::T>;
    /// The mean barycentric projection, written as `out` on the GPU.
    fn barycentric(
        &mut self,
        plans: &[&Self::T],
        t: &Self::T,
        out_chw: bool,
        out: DType,
    ) -> Result<Self::T>;
    /// OT's target masses from both branches' class maps in one `maps` [2K, N]
    /// ([`crate::ops::soft_union::soft_union_maps`]).
    fn soft_union(&mut self, maps: &Self::T, temperature: f32) -> Result<Self::T>;
    fn concat_rows(&mut self, parts: &[&Self::T]) -> Result<Self::T>;
    /// A ViT's token rows: `cls` [1, C] before `patches` [N, C], plus `pos` [1 + N, C], as
    /// `out` (the residual stream's dtype). The GPU plan records one dispatch
    /// ([`crate::ops::tokens`]); by default [`Backend::concat_rows`], the add, the cast.
    fn tokens(
        &mut self,
        cls: &Self::T,
        patches: &Self::T,
        pos: &Self::T,
        out: DType,
    ) -> Result<Self::T> {
        let x = self.concat_rows(&[cls, patches])?;
        let x = self.binary(&x, pos, Binary::Add)?;
        self.cast(&x, out)
    }
    /// The tokens of every map [C, ...] stacked, [sum pixels, C]: the GPU plan does it in
    /// one dispatch; by default a transpose of each, then [`Backend::concat_rows`].
    fn concat_tokens(&mut self, maps: &[&Self::T]) -> Result<Self::T> {
        let mut tokens = Vec::with_capacity(maps.len());
        for m in maps {
            let s = self.shape(m);
            let n = s[1..].iter().product();
            tokens.push(self.transpose(m, &[n, s[0]])?);
        }
        self.concat_rows(&tokens.iter().collect::<Vec<_>>())
    }
    fn slice_rows(&mut self, x: &Self::T, start: usize, count: usize) -> Result<Self::T>;
    /// [d0, rest] → [rest, d0], viewed as `out_shape`.
    fn transpose(&mut self, x: &Self::T, out_shape: &[usize]) -> Result<Self::T>;
    fn reshape(&mut self, x: &Self::T, shape: &[usize]) -> Result<Self::T>;
}
