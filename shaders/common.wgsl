// Shared by every kernel: activations, erf, and the flat workgroup index.
// The define step writes `enable f16;` and the variant's constants above this file.

const ACT_NONE: u32 = 0u;
const ACT_GELU: u32 = 1u;
const ACT_SILU: u32 = 2u;
const ACT_RELU: u32 = 3u;

// erf via the Chebyshev fit of erfc (Numerical Recipes), fractional error < 1.2e-7.
fn erf_f32(x: f32) -> f32 {
    let z = abs(x);
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = -z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418
        + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587
        + t * (-0.82215223 + t * 0.17087277))))))));
    let erfc_z = t * exp(p);
    return select(erfc_z - 1.0, 1.0 - erfc_z, x >= 0.0);
}

// GELU, exact erf form as PyTorch's default.
fn gelu(x: f32) -> f32 {
    return 0.5 * x * (1.0 + erf_f32(x * 0.7071067811865476));
}

fn sigmoid(x: f32) -> f32 {
    return 1.0 / (1.0 + exp(-x));
}

fn silu(x: f32) -> f32 {
    return x * sigmoid(x);
}

fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return gelu(x); }
        case 2u: { return silu(x); }
        case 3u: { return max(x, 0.0); }
        default: { return x; }
    }
}

// Workgroup index of a grid that `grid_1d` may have wrapped into y.
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}
