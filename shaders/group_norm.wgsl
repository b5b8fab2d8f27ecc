// GroupNorm on a [C, HW] map; one workgroup of 256 per group of C/G channels; statistics
// in f32; optional fused activation. This file holds what the two kernels share;
// group_norm_scalar.wgsl (one element at a time) or group_norm_vec4.wgsl (four) follows
// with x and y and the kernel. Defines: T (x, y), TW (gamma, beta), ACT: u32.

struct Params {
    channels: u32,
    hw: u32,
    groups: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> gamma: array<TW>;    // [C]
@group(0) @binding(3) var<storage, read> beta: array<TW>;     // [C]
