//! Reading a trained checkpoint's tensors: safetensors, or PyTorch's `.pth` zip format
//! ([`super::pth`]), in f32, f16 or bf16, with the weights at the top level or under
//! `state_dict`, and optional `module.` prefixes.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// A checkpoint's tensors by their (prefix-stripped) keys, as f32, with their file dtype.
pub struct Source {
    pub tensors: BTreeMap<String, HostTensor>,
    pub dtypes: BTreeMap<String, String>,
}

fn bf16_to_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(2)
        .map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16))
        .collect()
}

fn f16_to_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(2)
        .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
        .collect()
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// The key without a leading `state_dict.` and any `module.` prefixes.
pub fn strip_key(key: &str) -> &str {
    let mut k = key.strip_prefix("state_dict.").unwrap_or(key);
    while let Some(rest) = k.strip_prefix("module.") {
        k = rest;
    }
    k
}

impl Source {
    /// Reads `path` by its extension.
    pub fn read(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors") => Self::read_safetensors(path),
            Some("pth") | Some("pt") | Some("ckpt") => Self::read_pth(path),
            _ => Err(Error::Io(format!(
                "{}: unknown checkpoint type (expected .safetensors or .pth)",
                path.display()
            ))),
        }
    }

    /// Reads a `torch.save` zip checkpoint; a truncated or corrupted file is an error
    /// naming it.
    pub fn read_pth(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
        let (mut tensors, mut dtypes) = (BTreeMap::new(), BTreeMap::new());
        for (key, t, dtype) in super::pth::read(&bytes, &path.display().to_string())? {
            let k = strip_key(&key).to_string();
            dtypes.insert(k.clone(), dtype);
            if tensors.insert(k.clone(), t).is_some() {
                return Err(Error::Io(format!(
                    "{}: `{k}` appears twice once prefixes are stripped",
                    path.display()
                )));
            }
        }
        Ok(Source { tensors, dtypes })
    }

    /// Reads a safetensors checkpoint; a truncated or corrupted file is an error naming it.
    pub fn read_safetensors(path: &Path) -> Result<Self> {
        let what = |e: &dyn std::fmt::Display| Error::Io(format!("{}: {e}", path.display()));
        let bytes = std::fs::read(path).map_err(|e| what(&e))?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| what(&e))?;
        let (mut tensors, mut dtypes) = (BTreeMap::new(), BTreeMap::new());
        for (key, view) in st.iter() {
            let data = match view.dtype() {
                Dtype::F32 => f32s(view.data()),
                Dtype::F16 => f16_to_f32(view.data()),
                Dtype::BF16 => bf16_to_f32(view.data()),
                // Integer buffers (BN's num_batches_tracked) carry nothing the engine uses.
                Dtype::I64 | Dtype::I32 if key.ends_with("num_batches_tracked") => continue,
                other => {
                    return Err(what(&format!(
                        "`{key}` is {other:?}; floating-point tensors must be F32, F16 or BF16"
                    )))
                }
            };
            let k = strip_key(key).to_string();
            dtypes.insert(k.clone(), format!("{:?}", view.dtype()));
            if tensors
                .insert(k.clone(), HostTensor::new(view.shape(), data))
                .is_some()
            {
                return Err(what(&format!(
                    "`{k}` appears twice once prefixes are stripped"
                )));
            }
        }
        Ok(Source { tensors, dtypes })
    }
}
