// Shared by every kernel: activations, the unary ops, erf, and the flat workgroup index.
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

// Unary ops (`Unary::code` in ops/elementwise.rs), for elementwise.wgsl and for the
// kernels that apply one to their output (resize, cosine). `scale` is OP_SCALE's factor.
const OP_CAST: u32 = 0u;
const OP_GELU: u32 = 1u;
const OP_SIGMOID: u32 = 2u;
const OP_SILU: u32 = 3u;
const OP_SCALE: u32 = 4u;
const OP_ONE_MINUS: u32 = 5u;
const OP_SIGMOID_BELOW_HALF: u32 = 6u;

fn unary_op(x: f32, op: u32, scale: f32) -> f32 {
    switch op {
        case 1u: { return gelu(x); }
        case 2u: { return sigmoid(x); }
        case 3u: { return silu(x); }
        case 4u: { return x * scale; }
        case 5u: { return 1.0 - x; }
        case 6u: { return select(0.0, 1.0, sigmoid(x) < 0.5); }
        default: { return x; }
    }
}

// Workgroup index of a grid that `grid_1d` may have wrapped into y.
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// x as an f16 store keeps it, where `half` (else x): rounded to f16's 11 bits to nearest
// even, for values in f16's normal range. Done on the bits, since a compiler may fold
// f32(f16(x)) back to x (Mesa 26's does), which would skip the rounding.
fn as_stored(x: f32, half: bool) -> f32 {
    if (!half) {
        return x;
    }
    let b = bitcast<u32>(x);
    return bitcast<f32>((b + 0xfffu + ((b >> 13u) & 1u)) & 0xffffe000u);
}

// The sum of a vec4's four lanes, pairwise.
fn sum4(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}
