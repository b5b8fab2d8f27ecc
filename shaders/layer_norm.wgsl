// LayerNorm over the last axis; one workgroup of 256 per row; statistics in f32.
// Defines: T (x), TW (gamma, beta), TY (y).

struct Params {
    rows: u32,
    dim: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;         // [rows, dim]
@group(0) @binding(2) var<storage, read> gamma: array<TW>;    // [dim]
@group(0) @binding(3) var<storage, read> beta: array<TW>;     // [dim]
@group(0) @binding(4) var<storage, read_write> y: array<TY>;  // [rows, dim]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let row = flat_group(wid, nwg);
    if (row >= p.rows) {
        return; // uniform: the whole workgroup leaves together
    }
    let base = row * p.dim;
    var s = 0.0;
    for (var i = lid; i < p.dim; i += 256u) {
        s += f32(x[base + i]);
    }
    let mean = wg_sum(s, lid) / f32(p.dim);
    var q = 0.0;
    for (var i = lid; i < p.dim; i += 256u) {
        let d = f32(x[base + i]) - mean;
        q += d * d;
    }
    let inv = inverseSqrt(wg_sum(q, lid) / f32(p.dim) + p.eps);
    for (var i = lid; i < p.dim; i += 256u) {
        let v = (f32(x[base + i]) - mean) * inv;
        y[base + i] = TY(v * f32(gamma[i]) + f32(beta[i]));
    }
}
