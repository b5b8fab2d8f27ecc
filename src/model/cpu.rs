//! The CPU reference executor: every op through its plain-f32 reference in `crate::ops`.

use std::collections::BTreeMap;

use super::backend::{Backend, ConvSpec};
use super::weights::Weights;
use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::elementwise::{binary_ref, Binary};
use crate::ops::{attention, conv2d, layer_norm, layout, matmul, rope};
use crate::tensor::HostTensor;

/// Computes eagerly on the host; dumps are kept by name.
pub struct CpuBackend<'w> {
    weights: &'w Weights,
    pub dumps: BTreeMap<String, HostTensor>,
}

impl<'w> CpuBackend<'w> {
    pub fn new(weights: &'w Weights) -> Self {
        CpuBackend {
            weights,
            dumps: BTreeMap::new(),
        }
    }
}

impl Backend for CpuBackend<'_> {
    type T = HostTensor;

    fn weight(&mut self, name: &str) -> Result<HostTensor> {
        self.weights.get(name).cloned()
    }

    fn constant(&mut self, _name: &str, value: &HostTensor) -> Result<HostTensor> {
        Ok(value.clone())
    }

    fn input(&mut self, _name: &str, value: &HostTensor) -> Result<HostTensor> {
        Ok(value.clone())
    }

    fn shape(&self, t: &HostTensor) -> Vec<usize> {
        t.shape.clone()
    }

    fn dump(&mut self, name: &str, t: &HostTensor) -> Result<()> {
        if self.dumps.insert(name.to_string(), t.clone()).is_some() {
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
    ) -> Result<HostTensor> {
        Ok(matmul::matmul_ref(x, w, true, bias, act, residual))
    }

    fn layer_norm(
        &mut self,
        x: &HostTensor,
        gamma: &HostTensor,
        beta: &HostTensor,
        eps: f32,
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
    ) -> Result<HostTensor> {
        Ok(attention::attention_ref(q, k, v, heads, scale, None))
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

    fn concat_rows(&mut self, parts: &[&HostTensor]) -> Result<HostTensor> {
        Ok(layout::concat_rows_ref(parts))
    }

    fn slice_rows(&mut self, x: &HostTensor, start: usize, count: usize) -> Result<HostTensor> {
        Ok(layout::slice_rows_ref(x, start, count))
    }

    fn transpose(&mut self, x: &HostTensor, out_shape: &[usize]) -> Result<HostTensor> {
        Ok(layout::transpose_ref(x, out_shape))
    }
}
