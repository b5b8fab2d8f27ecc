//! Activations fused into kernels' epilogues, and their CPU reference.

/// Activation applied by an epilogue. The discriminants are the `ACT_*` codes of
/// `shaders/common.wgsl`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Activation {
    #[default]
    None = 0,
    /// Exact (erf) GELU, PyTorch's default.
    Gelu = 1,
    /// x * sigmoid(x).
    Silu = 2,
    Relu = 3,
}

impl Activation {
    /// The WGSL `ACT_*` code.
    pub fn code(self) -> u32 {
        self as u32
    }

    /// CPU reference.
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Gelu => gelu(x),
            Activation::Silu => silu(x),
            Activation::Relu => x.max(0.0),
        }
    }
}

/// erf through the Chebyshev fit of erfc (Numerical Recipes), in f64: fractional error
/// below 1.2e-7, which is under f32's resolution of GELU's output.
pub fn erf(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc_z = t * p.exp();
    if x >= 0.0 {
        1.0 - erfc_z
    } else {
        erfc_z - 1.0
    }
}

/// Exact GELU: 0.5 x (1 + erf(x / sqrt 2)).
pub fn gelu(x: f32) -> f32 {
    (0.5 * x as f64 * (1.0 + erf(x as f64 / std::f64::consts::SQRT_2))) as f32
}

pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

pub fn silu(x: f32) -> f32 {
    x * sigmoid(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_tabulated_values() {
        // Abramowitz & Stegun table 7.1.
        for (x, e) in [
            (0.0, 0.0),
            (0.5, 0.520_499_877_8),
            (1.0, 0.842_700_792_9),
            (2.0, 0.995_322_265_0),
            (-1.5, -0.966_105_146_5),
        ] {
            assert!((erf(x) - e).abs() < 2e-7, "erf({x}) = {} vs {e}", erf(x));
        }
    }
}
