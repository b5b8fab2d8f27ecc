//! A small seeded generator for test data and synthetic weights.

use crate::tensor::{numel, DType, HostTensor};

/// SplitMix64: small, fast, and good enough for test data and synthetic weights.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }

    /// A tensor of normal values times `scale`, rounded to `dtype` so that the CPU
    /// reference sees exactly what the GPU stores.
    pub fn tensor(&mut self, shape: &[usize], scale: f32, dtype: DType) -> HostTensor {
        let v: Vec<f32> = (0..numel(shape)).map(|_| self.normal() * scale).collect();
        HostTensor::new(shape, dtype.round(&v))
    }
}
