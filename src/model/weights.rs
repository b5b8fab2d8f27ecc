//! Weights by the engine's names, and deterministic synthetic weights for any config.

use std::collections::BTreeMap;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::rng::Rng;
use crate::tensor::{DType, HostTensor};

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
