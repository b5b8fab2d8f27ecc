//! The GPU executor's Linear layers: stacked weights as one GEMM, the GEMM core of each,
//! the GEMM that leaves an f32 stream's row statistics for the norms that read it, a
//! norm in front of Linear layers (`Backend::normed_linears`: in the GEMM or first), and
//! the few-row self-attention block made of them; `Backend::mlp` and
//! `Backend::self_attention` (gpu.rs) record through them.

use super::GpuBackend;
use crate::error::Result;
use crate::gpu::TensorId;
use crate::model::backend::{
    deform_apart, layer_weights, norm_first, one_layer, rope_first, After, Backend, FfnAfter,
    MlpLayer, NormIn, Roped, SelfAttn,
};
use crate::model::gpu_weights::stack_key;
use crate::ops::activation::Activation;
use crate::ops::attn_rows::{self, AttnRows};
use crate::ops::deform_attn::{self, DeformAttn};
use crate::ops::gemm::{Epilogue, Variant};
use crate::ops::matmul::{self, Prologue};
use crate::ops::mlp_rows::{self, RowLayer, RowMlp, RowPre};
use crate::tensor::DType;

impl GpuBackend<'_, '_> {
    /// [`Backend::normed_linears`]: the norm in the GEMM's prologue where the rows are
    /// few or their partial statistics are there, else the norm first.
    pub(super) fn record_normed_linears(
        &mut self,
        x: &TensorId,
        norm: NormIn<'_, TensorId>,
        layers: &[(String, Option<String>)],
        after: After<'_, TensorId>,
        out: Option<DType>,
    ) -> Result<Vec<TensorId>> {
        // The norm goes into the GEMM where its rows are few, or where the GEMM that
        // wrote them left their statistics (then no pass over them comes first).
        let partials = self
            .row_partials
            .get(x)
            .copied()
            .filter(|_| norm.gate.is_none());
        if !matmul::norm_fits(self.pb.ctx())
            || !(matmul::norm_pays(self.rows(*x)) || partials.is_some())
        {
            return norm_first(self, x, norm, layers, after, out);
        }
        let prologue = Prologue::Norm(matmul::RowNorm {
            gamma: *norm.gamma,
            beta: *norm.beta,
            eps: norm.eps,
            gate: norm.gate.copied(),
            partials,
        });
        // The GEMM reads what the norm would have written.
        let reads = norm.out.unwrap_or(self.pb.dtype(*x));
        let a = (x, prologue, reads);
        // As Backend::linears: `out`, else what A is read as.
        let planes_out = out.or(Some(reads));
        match after {
            After::Linears => Ok(self.stacked_linears(a, layers, planes_out, None)?.0),
            After::Roped(rope) => self.roped_linears(a, layers, planes_out, rope),
            After::Linear { act, residual } => {
                let (w, b) = one_layer(layers)?;
                let (w, bias) = layer_weights(self, w, b)?;
                let a = (*x, prologue, reads);
                let y = self.linear_matmul(a, w, (bias.as_ref(), act, residual), out, None)?;
                Ok(vec![y])
            }
        }
    }

    /// The weights `names` stacked ([`super::GpuWeights::stacked`]) as a constant of the plan
    /// [P, ...]; one weight is its own upload, viewed as [1, ...].
    pub(super) fn stacked_import(&mut self, names: Vec<Option<&str>>) -> Result<TensorId> {
        if let [Some(name)] = names[..] {
            let w = self.weight(name)?;
            let mut shape = vec![1];
            shape.extend_from_slice(self.pb.shape(w));
            return Ok(self.pb.view(&stack_key(&names), w, &shape));
        }
        let t = self.shared.stacked(self.pb.ctx(), self.weights, &names)?;
        Ok(self.pb.import(&stack_key(&names), t))
    }

    /// The weights `names` concatenated along their first dim
    /// ([`super::GpuWeights::concatenated`]) as a constant of the plan, viewed as one
    /// plane [1, sum N, ...].
    pub(super) fn concat_import(&mut self, names: &[&str]) -> Result<TensorId> {
        let t = self
            .shared
            .concatenated(self.pb.ctx(), self.weights, names)?;
        let id = self.pb.import(&format!("concat({})", names.join(", ")), t);
        let mut shape = vec![1];
        shape.extend_from_slice(self.pb.shape(id));
        Ok(self
            .pb
            .view(&format!("plane({})", self.pb.short(id)), id, &shape))
    }

    /// [`Backend::deform_sample`]: the value's, offsets' and logits' layers as one GEMM
    /// of `query` (their weights concatenated along N), `pos` added for the offsets' and
    /// logits' columns only ([`Prologue::AddFrom`]), its [Nq, V + heads L P 3] output read
    /// in place by [`deform_attn::deform_attn_packed`]. Where the value's columns end off
    /// a block boundary (narrow configs), the value is a Linear of its own and the GEMM
    /// is the other two's, of `query + pos`; layers without a bias run apart.
    pub(super) fn deform_packed(
        &mut self,
        (query, pos): (TensorId, TensorId),
        layers: &[(String, Option<String>); 3],
        refs: TensorId,
        opt: &DeformAttn,
    ) -> Result<TensorId> {
        let [(vw, Some(vb)), (ow, Some(ob)), (lw, Some(lb))] = layers else {
            return deform_apart(self, (&query, &pos), layers, &refs, opt);
        };
        let value_cols = self.weights.get(vw)?.shape[0];
        if opt.heads == 0 || !value_cols.is_multiple_of(opt.heads) {
            return deform_apart(self, (&query, &pos), layers, &refs, opt);
        }
        let fused = value_cols.is_multiple_of(matmul::ADD_FROM_STEP);
        let (value, prologue) = match fused {
            true => (None, Prologue::AddFrom(pos, value_cols)),
            false => {
                let (w, b) = layer_weights(self, vw, Some(vb))?;
                let none = Activation::None;
                let value = self.linear(&query, &w, b.as_ref(), none, None, None)?;
                (Some(value), Prologue::Add(pos, 1))
            }
        };
        let first = usize::from(!fused);
        let w = self.concat_import(&[&vw[..], ow, lw][first..])?;
        let b = self.concat_import(&[&vb[..], ob, lb][first..])?;
        let reads = self.pb.dtype(query);
        let variant = self.matmul_variant(query, reads, w);
        let packed = matmul::linear_planes(
            &mut self.pb,
            query,
            prologue,
            w,
            Some(b),
            reads,
            variant,
            None,
        )?;
        let head_dim = value_cols / opt.heads;
        deform_attn::deform_attn_packed(&mut self.pb, value, packed[0], refs, opt, head_dim)
    }

    /// [`Backend::linears`]: layers of one shape as one [`matmul::linear_planes`], reading
    /// `x` through `prologue` ([`Prologue::Add`]'s count is of layers) as a GEMM operand
    /// of dtype `reads` (for the choice of core). With `rope`, rotates in that GEMM's
    /// epilogue where it can; returns the outputs and whether they were rotated.
    pub(super) fn stacked_linears(
        &mut self,
        (x, prologue, reads): (&TensorId, Prologue, DType),
        layers: &[(String, Option<String>)],
        out: Option<DType>,
        rope: Option<Roped<'_, TensorId>>,
    ) -> Result<(Vec<TensorId>, bool)> {
        let out = out.unwrap_or(self.pb.dtype(*x));
        let shapes = layers
            .iter()
            .map(|(w, _)| Ok(self.weights.get(w)?.shape.clone()))
            .collect::<Result<Vec<_>>>()?;
        // Layers of one shape stack into one GEMM; others run one GEMM each.
        let groups: Vec<&[(String, Option<String>)]> = if shapes.iter().all(|s| s == &shapes[0]) {
            vec![layers]
        } else {
            layers.chunks(1).collect()
        };
        let mut outs = Vec::with_capacity(layers.len());
        let mut rotated = false;
        for group in groups {
            // Of this group's layers, those among the first `n` read the added input.
            let prologue = match prologue {
                Prologue::Add(a, n) => match n.saturating_sub(outs.len()).min(group.len()) {
                    0 => Prologue::None,
                    n => Prologue::Add(a, n),
                },
                p => p,
            };
            let ws: Vec<Option<&str>> = group.iter().map(|(w, _)| Some(w.as_str())).collect();
            let bs: Vec<Option<&str>> = group.iter().map(|(_, b)| b.as_deref()).collect();
            let w = self.stacked_import(ws)?;
            let b = match bs.iter().any(|b| b.is_some()) {
                true => Some(self.stacked_import(bs)?),
                false => None,
            };
            let variant = self.matmul_variant(*x, reads, w);
            // The rotation goes into the first group's epilogue where that group holds
            // the rotated layers and its core can ([`matmul::rope_fits`]).
            let plane_rope = rope
                .filter(|r| {
                    outs.is_empty()
                        && r.planes <= group.len()
                        && matmul::rope_fits(self.pb.ctx(), variant)
                })
                .map(|r| matmul::PlaneRope {
                    cos: *r.cos,
                    sin: *r.sin,
                    planes: r.planes,
                    start: r.start,
                    heads: r.heads,
                });
            rotated |= plane_rope.is_some();
            outs.extend(matmul::linear_planes(
                &mut self.pb,
                *x,
                prologue,
                w,
                b,
                out,
                variant,
                plane_rope,
            )?);
        }
        Ok((outs, rotated))
    }

    /// The GEMM core of a matmul or Linear layer with input `a` read as dtype `reads`
    /// (`a`'s own, or a norm's output fused into the GEMM): [`Variant::for_operands`]
    /// for its rows (every axis but the last).
    pub(super) fn matmul_variant(&self, a: TensorId, reads: DType, b: TensorId) -> Variant {
        Variant::for_operands(self.pb.ctx(), reads, self.pb.dtype(b)).for_rows(self.rows(a))
    }

    /// [`Backend::linear`]'s GEMM of `a` (the input, how the core reads it, and the dtype
    /// it is read as), with `out_norm` after its epilogue if any: the output is `out`,
    /// else the residual's dtype where there is one, else the dtype A is read as.
    pub(super) fn linear_matmul(
        &mut self,
        (x, prologue, reads): (TensorId, Prologue, DType),
        w: TensorId,
        (bias, act, residual): (Option<&TensorId>, Activation, Option<&TensorId>),
        out: Option<DType>,
        out_norm: Option<matmul::OutNorm>,
    ) -> Result<TensorId> {
        let out = out.or(residual.map(|r| self.pb.dtype(*r))).unwrap_or(reads);
        let opt = matmul::Matmul {
            trans_b: true,
            epilogue: Epilogue {
                bias: bias.copied(),
                act,
                residual: residual.copied(),
            },
            out: Some(out),
            variant: self.matmul_variant(x, reads, w),
            prologue,
            out_norm,
        };
        // An f32 residual stream of many rows (the backbones') is what later norms read:
        // its GEMM leaves them their statistics where its core can.
        let stream = residual.is_some() && out == DType::F32 && out_norm.is_none();
        if stream
            && !matmul::norm_pays(self.rows(x))
            && matmul::stats_fit(self.pb.ctx(), opt.variant)
        {
            let (y, stats) = matmul::matmul_with_stats(&mut self.pb, x, w, &opt)?;
            self.row_partials.insert(y, stats);
            return Ok(y);
        }
        matmul::matmul(&mut self.pb, x, w, &opt)
    }

    /// The one dispatch [`Backend::mlp`]'s chain runs as ([`mlp_rows`]), or `None` where it
    /// cannot: each output must be of the dtype each layer's own GEMM would write (the
    /// norm's where the first reads one, else x's) and the residual's, without a SwiGLU
    /// norm or both norms, on rows [`mlp_rows::fits`] takes.
    pub(super) fn row_mlp(
        &mut self,
        x: &TensorId,
        norm_in: Option<NormIn<'_, TensorId>>,
        layers: &[MlpLayer],
        residual: Option<&TensorId>,
        norm_out: Option<(&TensorId, &TensorId, f32)>,
    ) -> Result<Option<RowMlp>> {
        let out = norm_in.and_then(|n| n.out).unwrap_or(self.pb.dtype(*x));
        let mut mlp = RowMlp {
            residual: residual.copied(),
            out: Some(out),
            ..Default::default()
        };
        for (w, b, act) in layers {
            let (w, bias) = layer_weights(self, w, b.as_deref())?;
            mlp.layers.push(RowLayer { w, bias, act: *act });
        }
        let mut widths = vec![*self.pb.shape(*x).last().unwrap_or(&0)];
        widths.extend(mlp.layers.iter().map(|l| self.pb.shape(l.w)[0]));
        let one = self.pb.shape(*x).len() == 2
            && norm_in.is_none_or(|n| n.gate.is_none())
            && (norm_in.is_none() || norm_out.is_none())
            && residual.is_none_or(|r| self.pb.dtype(*r) == out)
            && mlp_rows::fits(self.pb.ctx(), self.rows(*x), &widths);
        let norm = |(gamma, beta, eps): (&TensorId, &TensorId, f32)| matmul::OutNorm {
            gamma: *gamma,
            beta: *beta,
            eps,
        };
        mlp.norm_in = norm_in.map(|n| norm((n.gamma, n.beta, n.eps)));
        mlp.norm_out = norm_out.map(norm);
        Ok(one.then_some(mlp))
    }

    /// [`Backend::linear_mlp`]'s one dispatch ([`mlp_rows::RowMlp::pre`]): where the
    /// residual Linear's GEMM would run on the plain core (whose arithmetic the kernel's
    /// Linear is), the adapter binds its buffers, and the MLP after it is one dispatch
    /// with its output of x's dtype; else `None`.
    pub(super) fn row_mlp_after(
        &mut self,
        a: &TensorId,
        (w, b): &(String, Option<String>),
        x: &TensorId,
        norm_in: Option<NormIn<'_, TensorId>>,
        layers: &[MlpLayer],
    ) -> Result<Option<RowMlp>> {
        let (w, bias) = layer_weights(self, w, b.as_deref())?;
        let dtype = self.pb.dtype(*x);
        if self.matmul_variant(*a, self.pb.dtype(*a), w) != Variant::Plain
            || !mlp_rows::pre_fits(self.pb.ctx())
            || norm_in.is_some_and(|n| n.out.is_some_and(|o| o != dtype))
        {
            return Ok(None);
        }
        let mlp = self.row_mlp(x, norm_in, layers, None, None)?;
        Ok(mlp.map(|m| RowMlp {
            pre: Some(RowPre { a: *a, w, bias }),
            ..m
        }))
    }

    /// [`Self::stacked_linears`] with `rope` on the first outputs: in the GEMM's epilogue
    /// where it can, else by [`rope_first`].
    pub(super) fn roped_linears(
        &mut self,
        a: (&TensorId, Prologue, DType),
        layers: &[(String, Option<String>)],
        out: Option<DType>,
        rope: Roped<'_, TensorId>,
    ) -> Result<Vec<TensorId>> {
        match self.stacked_linears(a, layers, out, Some(rope))? {
            (outs, true) => Ok(outs),
            (outs, false) => rope_first(self, outs, rope),
        }
    }

    /// The one dispatch [`Backend::self_attention`]'s block `a` of `x` runs as, or `None`
    /// where [`attn_rows`] cannot: x of more rows than it holds, a SwiGLU norm, both a norm
    /// and a position embedding, layers of other shapes than [W, W] (the FFN's [F, W] and
    /// [W, F]), or an FFN without its biases or with an activation after its second layer.
    pub(super) fn attn_rows_block(
        &mut self,
        x: TensorId,
        a: &SelfAttn<'_, TensorId>,
    ) -> Result<Option<AttnRows>> {
        let shape = self.pb.shape(x).to_vec();
        let &[m, w] = &shape[..] else {
            return Ok(None);
        };
        // The block's rows are of the dtype its input is stored in (the pre layer's
        // residual's where there is one); q, k and v of what their GEMM would write.
        let out_dtype = a
            .pre
            .as_ref()
            .map_or(self.pb.dtype(x), |p| self.pb.dtype(*p.residual));
        let inner = a.norm_in.and_then(|n| n.out).unwrap_or(out_dtype);
        let ffn = a.ffn.as_ref().map(|f| &f.layers);
        let fw = match ffn {
            Some([(w1, ..), _]) => self.weights.get(w1)?.shape.first().copied().unwrap_or(0),
            None => 0,
        };
        let mut shapes = vec![];
        for (name, _) in a
            .qkv
            .iter()
            .chain([&a.out])
            .chain(a.pre.as_ref().map(|p| &p.layer))
        {
            shapes.push((name.as_str(), vec![w, w]));
        }
        if let Some([(w1, b1, _), (w2, b2, act2)]) = ffn {
            if b1.is_none() || b2.is_none() || *act2 != Activation::None {
                return Ok(None);
            }
            shapes.extend([(w1.as_str(), vec![fw, w]), (w2.as_str(), vec![w, fw])]);
        }
        for (name, want) in shapes {
            if self.weights.get(name)?.shape != want {
                return Ok(None);
            }
        }
        let one = a.norm_in.is_none_or(|n| n.gate.is_none())
            && (a.norm_in.is_none() || a.pos.is_none())
            && a.pos.is_none_or(|p| self.pb.shape(*p) == shape)
            && a.pre
                .as_ref()
                .is_none_or(|p| self.pb.shape(*p.residual) == shape)
            && attn_rows::fits(self.pb.ctx(), m, w, a.heads, fw);
        if !one {
            return Ok(None);
        }
        let qkv = self.stacked_import(a.qkv.iter().map(|(w, _)| Some(w.as_str())).collect())?;
        let biases: Vec<Option<&str>> = a.qkv.iter().map(|(_, b)| b.as_deref()).collect();
        let qkv_bias = match biases.iter().any(|b| b.is_some()) {
            true => Some(self.stacked_import(biases)?),
            false => None,
        };
        let (out, out_bias) = layer_weights(self, &a.out.0, a.out.1.as_deref())?;
        let norm = |(gamma, beta, eps): (&TensorId, &TensorId, f32)| matmul::OutNorm {
            gamma: *gamma,
            beta: *beta,
            eps,
        };
        let pre = match &a.pre {
            Some(p) => {
                let (w, bias) = layer_weights(self, &p.layer.0, p.layer.1.as_deref())?;
                Some(attn_rows::PreLayer {
                    w,
                    bias,
                    residual: *p.residual,
                    norm: norm(p.norm),
                })
            }
            None => None,
        };
        let ffn = match &a.ffn {
            Some(FfnAfter {
                layers: [(w1, b1, act), (w2, b2, _)],
                norm: n,
            }) => {
                let (fc1, fc1_bias) = layer_weights(self, w1, b1.as_deref())?;
                let (fc2, fc2_bias) = layer_weights(self, w2, b2.as_deref())?;
                Some(attn_rows::FfnTail {
                    fc1,
                    fc1_bias: fc1_bias.expect("checked above"),
                    act: *act,
                    fc2,
                    fc2_bias: fc2_bias.expect("checked above"),
                    norm: norm(*n),
                })
            }
            None => None,
        };
        Ok(Some(AttnRows {
            pre,
            norm_in: a.norm_in.map(|n| norm((n.gamma, n.beta, n.eps))),
            pos: a.pos.copied(),
            qkv,
            qkv_bias,
            heads: a.heads,
            scale: a.scale,
            out,
            out_bias,
            norm_out: a.norm_out.map(norm),
            ffn,
            inner,
            out_dtype,
        }))
    }
}
