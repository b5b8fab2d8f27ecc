//! The weights' device copies that GPU plans share ([`GpuWeights`]), and the stacks of
//! several tensors a plan's fused GEMMs read.

use std::borrow::Cow;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::weights::Weights;
use crate::error::{Error, Result};
use crate::gpu::pack::Packer;
use crate::gpu::tensor::GpuTensor;
use crate::gpu::GpuContext;
use crate::tensor::{DType, HostTensor};

/// A weight file's tensors on one device, uploaded (as f16) the first time a plan asks
/// for each, and shared by every plan built with it: engines of one model on one
/// device, one per camera, hold one copy of the weights. The tensors are packed into a
/// few shared buffers ([`Packer`]), which keeps the host's cost of binding them low.
#[derive(Default)]
pub struct GpuWeights {
    uploaded: Mutex<Uploaded>,
}

#[derive(Default)]
struct Uploaded {
    tensors: HashMap<String, GpuTensor>,
    packer: Packer,
}

impl GpuWeights {
    pub fn new() -> Arc<Self> {
        Arc::default()
    }

    /// The device copy of `weights`' tensor `name`, uploaded now if it is not yet.
    pub(super) fn get(&self, ctx: &GpuContext, weights: &Weights, name: &str) -> Result<GpuTensor> {
        self.get_or_upload(ctx, name, || Ok(Cow::Borrowed(weights.get(name)?)))
    }

    /// The tensors `names` of one shape stacked along a new first dim ([P, ...]), made
    /// and uploaded the first time a plan asks; `None` stands for zeros of that shape
    /// (a layer without a bias beside ones with). The parts are not uploaded alone.
    pub(super) fn stacked(
        &self,
        ctx: &GpuContext,
        weights: &Weights,
        names: &[Option<&str>],
    ) -> Result<GpuTensor> {
        let key = stack_key(names);
        self.get_or_upload(ctx, &key, || {
            let parts: Vec<Option<&HostTensor>> = names
                .iter()
                .map(|n| n.map(|n| weights.get(n)).transpose())
                .collect::<Result<_>>()?;
            let shape = parts
                .iter()
                .flatten()
                .next()
                .map(|t| t.shape.clone())
                .ok_or_else(|| Error::Plan(format!("{key}: nothing to stack")))?;
            let numel: usize = shape.iter().product();
            let mut data = Vec::with_capacity(names.len() * numel);
            for p in &parts {
                match p {
                    Some(t) if t.shape == shape => data.extend_from_slice(&t.data),
                    Some(t) => {
                        return Err(Error::Plan(format!(
                            "{key}: {:?} does not stack with {shape:?}",
                            t.shape
                        )))
                    }
                    None => data.resize(data.len() + numel, 0.0),
                }
            }
            let mut full = vec![names.len()];
            full.extend_from_slice(&shape);
            Ok(Cow::Owned(HostTensor::new(&full, data)))
        })
    }

    /// The tensors `names` concatenated along their first dim ([sum N, ...]: Linear
    /// layers of one input as one, a row per output), made and uploaded the first time a
    /// plan asks. The parts are not uploaded alone.
    pub(super) fn concatenated(
        &self,
        ctx: &GpuContext,
        weights: &Weights,
        names: &[&str],
    ) -> Result<GpuTensor> {
        let key = format!("concat({})", names.join(", "));
        self.get_or_upload(ctx, &key, || {
            let parts: Vec<&HostTensor> = names
                .iter()
                .map(|n| weights.get(n))
                .collect::<Result<_>>()?;
            let first = parts
                .first()
                .ok_or_else(|| Error::Plan(format!("{key}: nothing to concatenate")))?;
            let rest = first.shape[1..].to_vec();
            if let Some(t) = parts.iter().find(|t| t.shape[1..] != rest[..]) {
                return Err(Error::Plan(format!(
                    "{key}: {:?} does not concatenate with {:?}",
                    t.shape, first.shape
                )));
            }
            let mut shape = vec![parts.iter().map(|t| t.shape[0]).sum()];
            shape.extend_from_slice(&rest);
            let data = parts.iter().flat_map(|t| t.data.iter().copied()).collect();
            Ok(Cow::Owned(HostTensor::new(&shape, data)))
        })
    }

    /// The device copy under `key`, uploaded (as f16) from `make` if there is none yet:
    /// a file's tensor as it is, or one made from several.
    fn get_or_upload<'a>(
        &self,
        ctx: &GpuContext,
        key: &str,
        make: impl FnOnce() -> Result<Cow<'a, HostTensor>>,
    ) -> Result<GpuTensor> {
        let mut up = self.uploaded.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(t) = up.tensors.get(key) {
            return Ok(t.clone());
        }
        let t = up.packer.upload(ctx, key, &*make()?, DType::F16);
        up.tensors.insert(key.to_string(), t.clone());
        Ok(t)
    }

    /// Bytes of device memory the weights uploaded so far hold (their shared buffers
    /// whole, room not yet taken included).
    pub fn bytes(&self) -> u64 {
        let up = self.uploaded.lock().unwrap_or_else(|p| p.into_inner());
        up.packer.reserved()
    }
}

/// The name of a stack of weights: `stack(a, b, 0)`, `0` for a part of zeros.
pub(super) fn stack_key(names: &[Option<&str>]) -> String {
    let parts: Vec<&str> = names.iter().map(|n| n.unwrap_or("0")).collect();
    format!("stack({})", parts.join(", "))
}
