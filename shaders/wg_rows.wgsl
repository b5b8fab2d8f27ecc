// Rows held in workgroup memory by kernels of 256 invocations that keep their few rows
// in `var<workgroup> h: array<f32, ...>` (mlp_rows.wgsl, attn_rows.wgsl). Needs
// reduce.wgsl's wg_sum; call from uniform control flow.

// (mean, variance) of the row h[at .. at + n]: two passes in f32, as the CPU reference.
fn wg_row_moments(at: u32, n: u32, t: u32) -> vec2<f32> {
    let inv_n = 1.0 / f32(n);
    var s = 0.0;
    for (var i = t; i < n; i += 256u) {
        s += h[at + i];
    }
    let mean = wg_sum(s, t) * inv_n;
    var q = 0.0;
    for (var i = t; i < n; i += 256u) {
        let e = h[at + i] - mean;
        q += e * e;
    }
    return vec2(mean, wg_sum(q, t) * inv_n);
}
