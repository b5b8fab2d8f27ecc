//! A network the GPU plan recorded ([`GpuModel`]): running it, setting its inputs and
//! reading its dumps back.

use std::collections::BTreeMap;

use crate::error::{Error, Result};
use crate::gpu::tensor::ReadBack;
use crate::gpu::{GpuContext, Plan, TensorId};
use crate::tensor::HostTensor;

/// A built network: its plan, input slots and dumped tensors.
pub struct GpuModel {
    pub plan: Plan,
    pub(super) inputs: Vec<(String, TensorId, HostTensor)>,
    pub(super) dumps: BTreeMap<String, (TensorId, Vec<usize>)>,
}

impl GpuModel {
    /// Writes the recorded inputs and runs one frame.
    pub fn run(&self, ctx: &GpuContext) -> Result<()> {
        self.write_inputs(ctx)?;
        self.plan.run(ctx)
    }

    /// Uploads the current input values.
    pub fn write_inputs(&self, ctx: &GpuContext) -> Result<()> {
        for (_, id, value) in &self.inputs {
            self.plan.write(ctx, *id, &value.data)?;
        }
        Ok(())
    }

    /// Replaces the value of the input `name` for the following runs; same shape only.
    pub fn set_input(&mut self, name: &str, value: &HostTensor) -> Result<()> {
        let (_, _, v) = self
            .inputs
            .iter_mut()
            .find(|(n, _, _)| n == name)
            .ok_or_else(|| Error::Plan(format!("the plan has no input `{name}`")))?;
        if v.shape != value.shape {
            return Err(Error::Plan(format!(
                "input `{name}`: the plan was built for {:?}, got {:?}",
                v.shape, value.shape
            )));
        }
        v.data.clone_from(&value.data);
        Ok(())
    }

    /// One dumped tensor, read back as f32 in its dump shape.
    pub fn read_dump(&self, ctx: &GpuContext, name: &str) -> Result<HostTensor> {
        let (id, shape) = self
            .dumps
            .get(name)
            .ok_or_else(|| Error::Plan(format!("the plan dumps no `{name}`")))?;
        Ok(HostTensor::new(shape, self.plan.read(ctx, *id)?.data))
    }

    /// A [`ReadBack`] of the dumps `names`, in their dump shapes, in that order.
    pub fn read_back(&self, ctx: &GpuContext, names: &[&str]) -> Result<ReadBack> {
        let tensors = names
            .iter()
            .map(|name| {
                let (id, shape) = self
                    .dumps
                    .get(*name)
                    .ok_or_else(|| Error::Plan(format!("the plan dumps no `{name}`")))?;
                let mut t = self.plan.tensor(*id)?.clone();
                t.shape.clone_from(shape); // the same elements, in the dump's shape
                Ok(t)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(ReadBack::new(ctx, tensors))
    }

    /// Every dumped tensor, read back as f32 in its dump shape.
    pub fn read_dumps(&self, ctx: &GpuContext) -> Result<BTreeMap<String, HostTensor>> {
        self.dumps
            .iter()
            .map(|(name, (id, shape))| {
                Ok((
                    name.clone(),
                    HostTensor::new(shape, self.plan.read(ctx, *id)?.data),
                ))
            })
            .collect()
    }
}
