// Cosine similarity of every row of x with each of a few vectors v, in f32:
// y[r, j] = x_r . v_j / (max(|x_r|, 1e-12) * max(|v_j|, 1e-12))   (F.normalize's eps).
// Then common.wgsl's unary op THEN on each (OP_CAST: none), with `scale`.
// One invocation per (r, j). Defines: CHANNELS_FIRST: bool (x is stored [dim, rows], as a
// [C, H, W] map's pixels); THEN: u32; T (x), TV (v).

struct Params {
    rows: u32,
    nv: u32,
    dim: u32,
    scale: f32,  // THEN's factor (OP_SCALE)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;          // [rows, dim] or [dim, rows]
@group(0) @binding(2) var<storage, read> v: array<TV>;         // [nv, dim]
@group(0) @binding(3) var<storage, read_write> y: array<f32>;  // [rows, nv]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.rows * p.nv) {
        return;
    }
    let r = i / p.nv;
    let j = i % p.nv;
    var dot = 0.0;
    var xx = 0.0;
    var vv = 0.0;
    for (var d = 0u; d < p.dim; d++) {
        var a = f32(x[r * p.dim + d]);
        if (CHANNELS_FIRST) {
            a = f32(x[d * p.rows + r]);
        }
        let b = f32(v[j * p.dim + d]);
        dot += a * b;
        xx += a * a;
        vv += b * b;
    }
    y[i] = unary_op(dot / (max(sqrt(xx), 1e-12) * max(sqrt(vv), 1e-12)), THEN, p.scale);
}
