//! The intermediate dump (DESIGN §2): named f32 tensors written to, and read from, a
//! safetensors file. Both executors produce the same map of names.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// Writes every tensor as float32 under its name.
pub fn write(path: &Path, tensors: &BTreeMap<String, HostTensor>) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                bytemuck::cast_slice(&t.data).to_vec(),
                t.shape.clone(),
            )
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(k, b, s)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| Error::Config(format!("dump: `{k}`: {e}")))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, None)
        .map_err(|e| Error::Config(format!("dump: writing {}: {e}", path.display())))?;
    crate::io::write_atomic(path, &bytes)
}

/// Reads a dump written by [`write()`] (or any safetensors file of float32 tensors).
pub fn read(path: &Path) -> Result<BTreeMap<String, HostTensor>> {
    let what =
        |e: &dyn std::fmt::Display| Error::Config(format!("dump: reading {}: {e}", path.display()));
    let bytes = std::fs::read(path).map_err(|e| what(&e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| what(&e))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.iter() {
        if view.dtype() != Dtype::F32 {
            return Err(what(&format!(
                "`{name}` is {:?}, expected F32",
                view.dtype()
            )));
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        out.insert(name.to_string(), HostTensor::new(view.shape(), data));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dump_round_trips_through_safetensors() {
        let mut m = BTreeMap::new();
        m.insert(
            "sag.weather".to_string(),
            HostTensor::new(&[4], vec![0.1, 0.2, 0.3, 0.4]),
        );
        m.insert(
            "score.rgb".to_string(),
            HostTensor::new(&[2, 1, 3], vec![1.0, -2.0, 3.5, 0.0, 1e-8, 7.0]),
        );
        let path =
            std::env::temp_dir().join(format!("otdrive-dump-{}.safetensors", std::process::id()));
        write(&path, &m).unwrap();
        let back = read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, m);
        let e = read(Path::new("/nonexistent/x.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/x.safetensors"), "{e}");
    }
}
