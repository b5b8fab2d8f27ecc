// Softmax over the last axis of softmax(x * scale); one workgroup of 256 per row; f32.
// Defines: T (x), TY (y).

struct Params {
    rows: u32,
    cols: u32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;         // [rows, cols]
@group(0) @binding(2) var<storage, read_write> y: array<TY>;  // [rows, cols]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let row = flat_group(wid, nwg);
    if (row >= p.rows) {
        return; // uniform: the whole workgroup leaves together
    }
    let base = row * p.cols;
    var m = -3.4e38;
    for (var i = lid; i < p.cols; i += 256u) {
        m = max(m, f32(x[base + i]) * p.scale);
    }
    m = wg_max(m, lid);
    var s = 0.0;
    for (var i = lid; i < p.cols; i += 256u) {
        s += exp(f32(x[base + i]) * p.scale - m);
    }
    let inv = 1.0 / wg_sum(s, lid);
    for (var i = lid; i < p.cols; i += 256u) {
        y[base + i] = TY(exp(f32(x[base + i]) * p.scale - m) * inv);
    }
}
