//! The interface the network is written against, once, and run by two executors: the
//! CPU reference ([`super::cpu::CpuBackend`], eager f32) and the GPU plan
//! ([`super::gpu::GpuBackend`], recorded dispatches). Model code holds no wgpu types.

use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::elementwise::Binary;
use crate::tensor::HostTensor;

/// Options of a convolution through the backend.
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec {
    pub stride: usize,
    pub pad: usize,
    pub act: Activation,
    /// Write token-major [Ho*Wo, Cout] instead of [Cout, Ho, Wo].
    pub out_tokens: bool,
}

/// One op per method; shapes and layouts are those of the op files in `crate::ops`.
pub trait Backend {
    /// A tensor of this executor: host data, or a tensor id in a plan.
    type T: Clone;

    /// The weight named `name` (the engine's name), [`crate::error::Error`] if absent.
    fn weight(&mut self, name: &str) -> Result<Self::T>;
    /// A constant computed by the model itself (RoPE tables, encodings), stored in f32.
    fn constant(&mut self, name: &str, value: &HostTensor) -> Result<Self::T>;
    /// A per-frame input.
    fn input(&mut self, name: &str, value: &HostTensor) -> Result<Self::T>;
    fn shape(&self, t: &Self::T) -> Vec<usize>;
    /// Records `t` under `name` for the intermediate dump.
    fn dump(&mut self, name: &str, t: &Self::T) -> Result<()>;

    /// `act(x @ w^T + bias) + residual`, `w` in Linear layout [N, K].
    fn linear(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        act: Activation,
        residual: Option<&Self::T>,
    ) -> Result<Self::T>;
    fn layer_norm(
        &mut self,
        x: &Self::T,
        gamma: &Self::T,
        beta: &Self::T,
        eps: f32,
    ) -> Result<Self::T>;
    /// Fused multi-head attention without a mask; `scale` multiplies q . k.
    fn attention(
        &mut self,
        q: &Self::T,
        k: &Self::T,
        v: &Self::T,
        heads: usize,
        scale: f32,
    ) -> Result<Self::T>;
    /// EVA02 RoPE on tokens `start..start + cos rows`.
    fn rope(
        &mut self,
        x: &Self::T,
        cos: &Self::T,
        sin: &Self::T,
        heads: usize,
        start: usize,
    ) -> Result<Self::T>;
    fn binary(&mut self, a: &Self::T, b: &Self::T, op: Binary) -> Result<Self::T>;
    fn conv2d(
        &mut self,
        x: &Self::T,
        w: &Self::T,
        bias: Option<&Self::T>,
        spec: ConvSpec,
    ) -> Result<Self::T>;
    fn concat_rows(&mut self, parts: &[&Self::T]) -> Result<Self::T>;
    fn slice_rows(&mut self, x: &Self::T, start: usize, count: usize) -> Result<Self::T>;
    /// [d0, rest] → [rest, d0], viewed as `out_shape`.
    fn transpose(&mut self, x: &Self::T, out_shape: &[usize]) -> Result<Self::T>;
}
