//! The GPU executor: the same network recorded into a plan, built once per config and
//! input size; a frame writes the inputs, encodes the dispatches and submits once.

use std::collections::{BTreeMap, HashMap};

use super::backend::{Backend, ConvSpec};
use super::weights::Weights;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, Plan, PlanBuilder, TensorId};
use crate::ops::activation::Activation;
use crate::ops::elementwise::{binary, Binary};
use crate::ops::gemm::Epilogue;
use crate::ops::{attention, conv2d, layer_norm, layout, matmul, rope};
use crate::tensor::{DType, HostTensor};

/// Records the network into a [`PlanBuilder`]; weights are uploaded once, as f16.
pub struct GpuBackend<'c, 'w> {
    pb: PlanBuilder<'c>,
    weights: &'w Weights,
    uploaded: HashMap<String, TensorId>,
    inputs: Vec<(TensorId, HostTensor)>,
    dumps: BTreeMap<String, TensorId>,
}

impl<'c, 'w> GpuBackend<'c, 'w> {
    pub fn new(ctx: &'c GpuContext, weights: &'w Weights) -> Self {
        GpuBackend {
            pb: PlanBuilder::new(ctx),
            weights,
            uploaded: HashMap::new(),
            inputs: Vec::new(),
            dumps: BTreeMap::new(),
        }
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

/// A built network: its plan, input slots and dumped tensors.
pub struct GpuModel {
    pub plan: Plan,
    inputs: Vec<(TensorId, HostTensor)>,
    dumps: BTreeMap<String, TensorId>,
}

impl GpuModel {
    /// Writes the recorded inputs and runs one frame.
    pub fn run(&self, ctx: &GpuContext) -> Result<()> {
        for (id, value) in &self.inputs {
            self.plan.write(ctx, *id, &value.data)?;
        }
        self.plan.run(ctx)
    }

    /// Every dumped tensor, read back as f32.
    pub fn read_dumps(&self, ctx: &GpuContext) -> Result<BTreeMap<String, HostTensor>> {
        self.dumps
            .iter()
            .map(|(name, &id)| Ok((name.clone(), self.plan.read(ctx, id)?)))
            .collect()
    }
}

impl Backend for GpuBackend<'_, '_> {
    type T = TensorId;

    fn weight(&mut self, name: &str) -> Result<TensorId> {
        if let Some(&id) = self.uploaded.get(name) {
            return Ok(id);
        }
        let id = self.pb.constant(name, self.weights.get(name)?, DType::F16);
        self.uploaded.insert(name.to_string(), id);
        Ok(id)
    }

    fn constant(&mut self, name: &str, value: &HostTensor) -> Result<TensorId> {
        Ok(self.pb.constant(name, value, DType::F32))
    }

    fn input(&mut self, name: &str, value: &HostTensor) -> Result<TensorId> {
        let id = self.pb.input(name, &value.shape, DType::F16);
        self.inputs.push((id, value.clone()));
        Ok(id)
    }

    fn shape(&self, t: &TensorId) -> Vec<usize> {
        self.pb.shape(*t).to_vec()
    }

    fn dump(&mut self, name: &str, t: &TensorId) -> Result<()> {
        self.pb.keep(*t);
        if self.dumps.insert(name.to_string(), *t).is_some() {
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
    ) -> Result<TensorId> {
        let epilogue = Epilogue {
            bias: bias.copied(),
            act,
            residual: residual.copied(),
        };
        matmul::matmul(
            &mut self.pb,
            *x,
            *w,
            &matmul::Matmul {
                trans_b: true,
                epilogue,
                ..Default::default()
            },
        )
    }

    fn layer_norm(
        &mut self,
        x: &TensorId,
        gamma: &TensorId,
        beta: &TensorId,
        eps: f32,
    ) -> Result<TensorId> {
        layer_norm::layer_norm(&mut self.pb, *x, *gamma, *beta, eps)
    }

    fn attention(
        &mut self,
        q: &TensorId,
        k: &TensorId,
        v: &TensorId,
        heads: usize,
        scale: f32,
    ) -> Result<TensorId> {
        let opt = attention::Attention {
            heads,
            scale,
            mask: None,
            kernel: attention::Kernel::Auto,
        };
        attention::attention(&mut self.pb, *q, *k, *v, &opt)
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
            ..Default::default()
        };
        conv2d::conv2d(&mut self.pb, *x, *w, &opt)
    }

    fn concat_rows(&mut self, parts: &[&TensorId]) -> Result<TensorId> {
        let ids: Vec<TensorId> = parts.iter().map(|&&p| p).collect();
        layout::concat_rows(&mut self.pb, &ids)
    }

    fn slice_rows(&mut self, x: &TensorId, start: usize, count: usize) -> Result<TensorId> {
        layout::slice_rows(&mut self.pb, *x, start, count)
    }

    fn transpose(&mut self, x: &TensorId, out_shape: &[usize]) -> Result<TensorId> {
        layout::transpose(&mut self.pb, *x, out_shape)
    }
}
