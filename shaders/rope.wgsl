// EVA02 2-D rotary embedding on tokens [start, start + count); other tokens are copied.
// Rows are tokens `row % period`: a stack of planes (q and k) `period` rows apart.
// y[t, h, d] = x[t, h, d] * cos[t - start, d] + rot(x)[t, h, d] * sin[t - start, d],
// rot pairs (x0, x1) -> (-x1, x0). One invocation per element. Defines: T.

struct Params {
    rows: u32,
    heads: u32,
    head_dim: u32,
    start: u32,
    count: u32,
    period: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;          // [rows, heads * head_dim]
@group(0) @binding(2) var<storage, read> cos_t: array<f32>;    // [count, head_dim]
@group(0) @binding(3) var<storage, read> sin_t: array<f32>;    // [count, head_dim]
@group(0) @binding(4) var<storage, read_write> y: array<T>;    // [rows, heads * head_dim]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let width = p.heads * p.head_dim;
    if (i >= p.rows * width) {
        return;
    }
    let t = (i / width) % p.period;
    let d = i % p.head_dim;
    let v = f32(x[i]);
    if (t < p.start || t >= p.start + p.count) {
        y[i] = T(v);
        return;
    }
    // Partner of d in its pair: d+1 for even d (rot = -x[d+1]), d-1 for odd d (rot = x[d-1]).
    var rot = f32(x[i - 1u]);
    if (d % 2u == 0u) {
        rot = -f32(x[i + 1u]);
    }
    let r = (t - p.start) * p.head_dim + d;
    y[i] = T(v * cos_t[r] + rot * sin_t[r]);
}
