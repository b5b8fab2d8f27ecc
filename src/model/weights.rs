//! Weights by the engine's names, and deterministic synthetic weights for any config.

use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::config::{Config, METADATA_KEY};
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::tensor::{DType, HostTensor};

/// Metadata key of the weight format's version, and the version this engine writes.
pub const FORMAT_KEY: &str = "otdrive.format";
pub const FORMAT_VERSION: &str = "1";

/// How a synthetic tensor is drawn; scales follow a trained network's so every path
/// contributes (no gate is left at zero).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// Normal with this standard deviation.
    Normal(f32),
    /// 1 + Normal(sigma): LayerNorm gains.
    OnePlusNormal(f32),
    /// A fixed value everywhere (temperatures).
    Const(f32),
}

/// A weight the model reads: name, shape, and how to synthesise it.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

impl Spec {
    pub fn new(name: impl Into<String>, shape: &[usize], init: Init) -> Self {
        Spec {
            name: name.into(),
            shape: shape.to_vec(),
            init,
        }
    }
}

/// A Linear layer's weight [out, inp] (std 1/sqrt(inp)) and, when `bias`, its bias.
pub fn linear_specs(out: &mut Vec<Spec>, name: &str, inp: usize, outp: usize, bias: bool) {
    out.push(Spec::new(
        format!("{name}.weight"),
        &[outp, inp],
        Init::Normal(1.0 / (inp as f32).sqrt()),
    ));
    if bias {
        out.push(Spec::new(
            format!("{name}.bias"),
            &[outp],
            Init::Normal(0.02),
        ));
    }
}

/// A LayerNorm's gain and bias over `dim`.
pub fn norm_specs(out: &mut Vec<Spec>, name: &str, dim: usize) {
    out.push(Spec::new(
        format!("{name}.weight"),
        &[dim],
        Init::OnePlusNormal(0.1),
    ));
    out.push(Spec::new(
        format!("{name}.bias"),
        &[dim],
        Init::Normal(0.02),
    ));
}

/// Host weights by name, every value representable in f16 (what the GPU stores).
#[derive(Clone, Debug, Default)]
pub struct Weights {
    pub config: Option<Config>,
    map: BTreeMap<String, HostTensor>,
}

impl Weights {
    /// Draws every spec from a seeded generator, rounded to f16.
    pub fn synthetic(config: &Config, specs: &[Spec], seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let mut map = BTreeMap::new();
        for s in specs {
            let n: usize = s.shape.iter().product();
            let v: Vec<f32> = (0..n)
                .map(|_| match s.init {
                    Init::Normal(sd) => rng.normal() * sd,
                    Init::OnePlusNormal(sd) => 1.0 + rng.normal() * sd,
                    Init::Const(v) => v,
                })
                .collect();
            map.insert(
                s.name.clone(),
                HostTensor::new(&s.shape, DType::F16.round(&v)),
            );
        }
        Weights {
            config: Some(config.clone()),
            map,
        }
    }

    /// Weights of `config` from tensors already under the engine's names.
    pub fn from_map(config: Config, map: BTreeMap<String, HostTensor>) -> Self {
        Weights {
            config: Some(config),
            map,
        }
    }

    /// Every tensor by name.
    pub fn tensors(&self) -> &BTreeMap<String, HostTensor> {
        &self.map
    }

    /// Writes the engine's weight file: tensors under the engine's names, with
    /// `otdrive.format` and `otdrive.config` in the metadata. A tensor is stored as FP16
    /// when f16 holds its values exactly (every trained weight of an f16-exact checkpoint
    /// and every synthetic one), else as F32 (values the converter derives, such as
    /// BN-folded convolutions), so the f32 reference keeps their precision; the GPU
    /// rounds every weight to f16 at upload either way.
    ///
    /// The file is the same bytes for the same weights: the header's keys are sorted and
    /// the data follows in name order (safetensors' own writer orders the metadata by a
    /// randomly seeded hash map).
    pub fn save(&self, path: &Path) -> Result<()> {
        let config = self
            .config
            .as_ref()
            .ok_or_else(|| Error::Config("weights: no config to save".into()))?;
        self.check()
            .map_err(|e| Error::Config(format!("weights: not writing {}: {e}", path.display())))?;
        // serde_json's default map is ordered by key.
        let mut header = serde_json::Map::new();
        header.insert(
            "__metadata__".into(),
            serde_json::json!({ FORMAT_KEY: FORMAT_VERSION, METADATA_KEY: config.to_json() }),
        );
        let mut data = Vec::new();
        for (name, t) in &self.map {
            let (dtype, bytes) = if DType::F16.round(&t.data) == t.data {
                ("F16", DType::F16.encode(&t.data))
            } else {
                ("F32", DType::F32.encode(&t.data))
            };
            header.insert(
                name.clone(),
                serde_json::json!({
                    "dtype": dtype,
                    "shape": t.shape,
                    "data_offsets": [data.len(), data.len() + bytes.len()],
                }),
            );
            data.extend_from_slice(&bytes);
        }
        let mut text = serde_json::Value::Object(header).to_string();
        while !text.len().is_multiple_of(8) {
            text.push(' '); // the format pads the header to 8 bytes
        }
        let mut file = (text.len() as u64).to_le_bytes().to_vec();
        file.extend_from_slice(text.as_bytes());
        file.extend_from_slice(&data);
        crate::io::write_atomic(path, &file)
    }

    /// Checks the tensors against the network of their config: every tensor it reads
    /// present with its shape, none it does not read, every value finite. One error lists
    /// every problem (the first few of each kind).
    pub fn check(&self) -> Result<()> {
        let config = self
            .config
            .as_ref()
            .ok_or_else(|| Error::Config("no otdrive.config".into()))?;
        let specs = crate::model::network::specs(config);
        let mut problems = Vec::new();
        let mut push = |kind: &str, names: Vec<String>| {
            if !names.is_empty() {
                let more = names.len().saturating_sub(5);
                let mut list = names.into_iter().take(5).collect::<Vec<_>>().join(", ");
                if more > 0 {
                    list += &format!(" and {more} more");
                }
                problems.push(format!("{kind}: {list}"));
            }
        };
        push(
            "missing",
            specs
                .iter()
                .filter(|s| !self.map.contains_key(&s.name))
                .map(|s| format!("`{}` {:?}", s.name, s.shape))
                .collect(),
        );
        push(
            "not read by the network",
            self.map
                .keys()
                .filter(|k| !specs.iter().any(|s| &s.name == *k))
                .map(|k| format!("`{k}`"))
                .collect(),
        );
        push(
            "wrong shape",
            specs
                .iter()
                .filter_map(|s| {
                    let t = self.map.get(&s.name)?;
                    (t.shape != s.shape)
                        .then(|| format!("`{}` is {:?}, expected {:?}", s.name, t.shape, s.shape))
                })
                .collect(),
        );
        push(
            "non-finite values",
            self.map
                .iter()
                .filter_map(|(k, t)| {
                    let bad = t.data.iter().filter(|v| !v.is_finite()).count();
                    (bad > 0).then(|| format!("`{k}` ({bad} of {})", t.data.len()))
                })
                .collect(),
        );
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Config(format!(
                "weights for config `{}`: {}",
                config.name,
                problems.join("; ")
            )))
        }
    }

    /// Reads a weight file written by [`Weights::save`] (or `otdrive-convert`); the config
    /// comes from its metadata and is validated.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path)
            .map_err(|e| Error::Config(format!("weights: {}: {e}", path.display())))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// [`Weights::load`] of a file's bytes; errors name `what` (the file).
    pub fn from_bytes(bytes: &[u8], what: &str) -> Result<Self> {
        let what = |e: &dyn std::fmt::Display| Error::Config(format!("weights: {what}: {e}"));
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| what(&e))?;
        let meta = header.metadata().clone().unwrap_or_default();
        match meta.get(FORMAT_KEY).map(String::as_str) {
            Some(FORMAT_VERSION) => {}
            other => {
                return Err(what(&format!(
                    "{FORMAT_KEY} is {other:?}, this engine reads {FORMAT_VERSION:?}"
                )))
            }
        }
        let config = Config::from_json(
            meta.get(METADATA_KEY)
                .ok_or_else(|| what(&format!("no {METADATA_KEY} in the metadata")))?,
        )
        .map_err(|e| what(&format!("{METADATA_KEY}: {e}")))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| what(&e))?;
        let mut map = BTreeMap::new();
        for (name, view) in st.iter() {
            let dtype = match view.dtype() {
                Dtype::F16 => DType::F16,
                Dtype::F32 => DType::F32,
                other => return Err(what(&format!("`{name}` is {other:?}; expected F16 or F32"))),
            };
            map.insert(
                name.to_string(),
                HostTensor::new(view.shape(), dtype.decode(view.data())),
            );
        }
        let w = Weights {
            config: Some(config),
            map,
        };
        w.check().map_err(|e| what(&e))?;
        Ok(w)
    }

    /// The tensor named `name`.
    pub fn get(&self, name: &str) -> Result<&HostTensor> {
        self.map
            .get(name)
            .ok_or_else(|| Error::Config(format!("weights: `{name}` is missing")))
    }

    /// A one-element tensor's value (temperatures such as `tau`).
    pub fn scalar(&self, name: &str) -> Result<f32> {
        let t = self.get(name)?;
        match t.data.as_slice() {
            [v] => Ok(*v),
            _ => Err(Error::Config(format!(
                "weights: `{name}` has shape {:?}, expected a scalar",
                t.shape
            ))),
        }
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network;

    #[test]
    fn synthetic_weights_are_deterministic_and_round_trip_with_their_config() {
        let c = Config::tiny();
        let specs = network::specs(&c);
        let (a, b) = (
            Weights::synthetic(&c, &specs, 9),
            Weights::synthetic(&c, &specs, 9),
        );
        assert_eq!(a.map, b.map, "the same seed gives the same weights");
        assert_ne!(a.map, Weights::synthetic(&c, &specs, 10).map);
        for name in ["gamma", "gamma_sne"] {
            assert!(
                a.get(name).unwrap().data.iter().all(|&v| v != 0.0),
                "{name} must not be left at zero"
            );
        }
        let path = std::env::temp_dir().join(format!(
            "otdrive-weights-{}.safetensors",
            std::process::id()
        ));
        a.save(&path).unwrap();
        let back = Weights::load(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back.config.as_ref(), Some(&c));
        assert_eq!(
            back.map, a.map,
            "f16-representable values survive the f16 file exactly"
        );
        assert!(Weights::load(Path::new("/nonexistent.safetensors"))
            .unwrap_err()
            .to_string()
            .contains("/nonexistent.safetensors"));
    }
}

#[cfg(test)]
#[path = "weights_tests.rs"]
mod bad_files;
