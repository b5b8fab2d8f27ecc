//! The CPU reference executor: every op through its plain-f32 reference in `crate::ops`
//! (Sinkhorn in f64, log domain).

use std::collections::BTreeMap;

use super::backend::{Backend, ConvSpec};
use super::weights::Weights;
use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::d2nt::{self, Intrinsics, Version};
use crate::ops::deform_attn::{self, DeformAttn};
use crate::ops::elementwise::{binary_ref, unary_ref, Binary, Unary};
use crate::ops::preprocess::{self, NormalLayout};
use crate::ops::resize::Mode;
use crate::ops::sinkhorn::{plans_ref, Sinkhorn};
use crate::ops::{
    attention, barycentric, conv2d, conv_transpose, cosine, group_norm, layer_norm, layout, matmul,
    resize, rope, seg_map, soft_union, softmax,
};
use crate::tensor::{DType, HostTensor};

/// Computes eagerly on the host; dumps are kept by name.
pub struct CpuBackend<'w> {
    weights: &'w Weights,
    pub dumps: BTreeMap<String, HostTensor>,
    /// Another run's logits by dump name, on which threshold decisions are made instead
    /// of this run's own ([`Backend::decision_logits`]).
    decide_on: BTreeMap<String, HostTensor>,
}

impl<'w> CpuBackend<'w> {
    pub fn new(weights: &'w Weights) -> Self {
        CpuBackend {
            weights,
            dumps: BTreeMap::new(),
            decide_on: BTreeMap::new(),
        }
    }

    /// Makes every threshold decision on the tensor of that name in `other` (another
    /// run's dumps, shaped as this run's), so that both runs hide the same keys: what the
    /// tests use to compare two runs past a decision that their rounding made differently.
    pub fn deciding_as(mut self, other: &BTreeMap<String, HostTensor>) -> Self {
        self.decide_on = other
            .iter()
            .filter(|(name, _)| name.starts_with("dec.") && name.ends_with(".mask"))
            .map(|(name, t)| (name.clone(), t.clone()))
            .collect();
        self
    }
}

impl Backend for CpuBackend<'_> {
    type T = HostTensor;

    fn decision_logits(&mut self, name: &str, x: &HostTensor) -> Result<HostTensor> {
        match self.decide_on.get(name) {
            Some(t) if t.shape == x.shape => Ok(t.clone()),
            Some(t) => Err(Error::Plan(format!(
                "decision `{name}`: the other run's {:?} is not this run's {:?}",
                t.shape, x.shape
            ))),
            None => Ok(x.clone()),
        }
    }

    fn weight(&mut self, name: &str) -> Result<HostTensor> {
        self.weights.get(name).cloned()
    }

    fn scalar(&mut self, name: &str) -> Result<f32> {
        self.weights.scalar(name)
    }

    fn host_weight(&mut self, name: &str) -> Result<HostTensor> {
        self.weight(name) // the reference's weights are host tensors already
    }

    fn constant(&mut self, _name: &str, value: &HostTensor, _: DType) -> Result<HostTensor> {
        Ok(value.clone())
    }

    fn input(&mut self, _name: &str, value: &HostTensor, _dtype: DType) -> Result<HostTensor> {
        Ok(value.clone())
    }

    fn shape(&self, t: &HostTensor) -> Vec<usize> {
        t.shape.clone()
    }

    fn dump_as(&mut self, name: &str, t: &HostTensor, shape: &[usize]) -> Result<()> {
        let t = layout_reshape(t, shape, name)?;
        if self.dumps.insert(name.to_string(), t).is_some() {
            return Err(Error::Plan(format!("dump `{name}` recorded twice")));
        }
        Ok(())
    }

    fn linear(
        &mut self,
        x: &HostTensor,
        w: &HostTensor,
        bias: Option<&HostTensor>,
        act: Activation,
        residual: Option<&HostTensor>,
        _out: Option<DType>,
    ) -> Result<HostTensor> {
        Ok(matmul::matmul_ref(x, w, true, bias, act, residual))
    }

    fn matmul(&mut self, a: &HostTensor, b: &HostTensor) -> Result<HostTensor> {
        Ok(matmul::matmul_ref(
            a,
            b,
            false,
            None,
            Activation::None,
            None,
        ))
    }

    fn layer_norm(
        &mut self,
        x: &HostTensor,
        gamma: &HostTensor,
        beta: &HostTensor,
        eps: f32,
        _out: Option<DType>,
    ) -> Result<HostTensor> {
        Ok(layer_norm::layer_norm_ref(x, gamma, beta, eps))
    }

    fn attention(
        &mut self,
        q: &HostTensor,
        k: &HostTensor,
        v: &HostTensor,
        heads: usize,
        scale: f32,
        mask: Option<&HostTensor>,
    ) -> Result<HostTensor> {
        Ok(attention::attention_ref(q, k, v, heads, scale, mask))
    }

    fn group_norm(
        &mut self,
        x: &HostTensor,
        gamma: &HostTensor,
        beta: &HostTensor,
        groups: usize,
        eps: f32,
        act: Activation,
    ) -> Result<HostTensor> {
        Ok(group_norm::group_norm_ref(x, gamma, beta, groups, eps, act))
    }

    fn deform_attn(
        &mut self,
        value: &HostTensor,
        offsets: &HostTensor,
        logits: &HostTensor,
        refs: &HostTensor,
        opt: &DeformAttn,
    ) -> Result<HostTensor> {
        deform_attn::deform_attn_ref(value, offsets, logits, refs, opt)
    }

    fn seg_map(&mut self, cls: &HostTensor, mask: &HostTensor) -> Result<HostTensor> {
        seg_map::seg_map_ref(cls, mask)
    }

    fn preprocess_rgb(
        &mut self,
        x: &HostTensor,
        size: usize,
        mean: [f32; 3],
        std: [f32; 3],
    ) -> Result<HostTensor> {
        Ok(preprocess::rgb_ref(x, size, mean, std))
    }

    fn preprocess_normal(
        &mut self,
        x: &HostTensor,
        size: usize,
        layout: NormalLayout,
    ) -> Result<HostTensor> {
        Ok(preprocess::normal_ref(x, size, layout))
    }

    fn d2nt(&mut self, depth: &HostTensor, k: &Intrinsics, version: Version) -> Result<HostTensor> {
        Ok(d2nt::d2nt_ref(depth, k, version))
    }

    fn rope(
        &mut self,
        x: &HostTensor,
        cos: &HostTensor,
        sin: &HostTensor,
        heads: usize,
        start: usize,
    ) -> Result<HostTensor> {
        Ok(rope::rope_ref(x, cos, sin, heads, start))
    }

    fn unary(&mut self, x: &HostTensor, op: Unary) -> Result<HostTensor> {
        Ok(unary_ref(x, op))
    }

    fn cast(&mut self, x: &HostTensor, _dtype: DType) -> Result<HostTensor> {
        Ok(x.clone()) // the reference stays in f32
    }

    fn binary(&mut self, a: &HostTensor, b: &HostTensor, op: Binary) -> Result<HostTensor> {
        Ok(binary_ref(a, b, op))
    }

    fn conv2d(
        &mut self,
        x: &HostTensor,
        w: &HostTensor,
        bias: Option<&HostTensor>,
        spec: ConvSpec,
    ) -> Result<HostTensor> {
        Ok(conv2d::conv2d_ref(
            x,
            w,
            bias,
            spec.stride,
            spec.pad,
            spec.act,
            spec.out_tokens,
        ))
    }

    fn conv_transpose(
        &mut self,
        x: &HostTensor,
        w: &HostTensor,
        bias: Option<&HostTensor>,
        act: Activation,
    ) -> Result<HostTensor> {
        Ok(conv_transpose::conv_transpose_ref(x, w, bias, act))
    }

    fn cosine(&mut self, x: &HostTensor, v: &HostTensor) -> Result<HostTensor> {
        Ok(cosine::cosine_ref(x, v))
    }

    fn softmax(&mut self, x: &HostTensor, scale: f32) -> Result<HostTensor> {
        Ok(softmax::softmax_ref(x, scale))
    }

    fn resize(&mut self, x: &HostTensor, size: (usize, usize), mode: Mode) -> Result<HostTensor> {
        Ok(resize::resize_ref(x, size, mode))
    }

    fn sinkhorn(
        &mut self,
        cost: &HostTensor,
        nu: &HostTensor,
        opt: &Sinkhorn,
    ) -> Result<HostTensor> {
        Ok(plans_ref(cost, &nu.data, opt))
    }

    fn barycentric(
        &mut self,
        plans: &[&HostTensor],
        t: &HostTensor,
        out_chw: bool,
        _out: DType,
    ) -> Result<HostTensor> {
        Ok(barycentric::barycentric_ref(plans, t, out_chw))
    }

    fn soft_union(&mut self, maps: &HostTensor, temperature: f32) -> Result<HostTensor> {
        Ok(soft_union::soft_union_maps_ref(maps, temperature))
    }

    fn concat_rows(&mut self, parts: &[&HostTensor]) -> Result<HostTensor> {
        Ok(layout::concat_rows_ref(parts))
    }

    fn slice_rows(&mut self, x: &HostTensor, start: usize, count: usize) -> Result<HostTensor> {
        Ok(layout::slice_rows_ref(x, start, count))
    }

    fn transpose(&mut self, x: &HostTensor, out_shape: &[usize]) -> Result<HostTensor> {
        Ok(layout::transpose_ref(x, out_shape))
    }

    fn reshape(&mut self, x: &HostTensor, shape: &[usize]) -> Result<HostTensor> {
        layout_reshape(x, shape, "reshape")
    }
}

fn layout_reshape(x: &HostTensor, shape: &[usize], what: &str) -> Result<HostTensor> {
    if shape.iter().product::<usize>() != x.numel() {
        return Err(Error::Plan(format!(
            "{what}: {:?} cannot be viewed as {shape:?}",
            x.shape
        )));
    }
    Ok(HostTensor::new(shape, x.data.clone()))
}
