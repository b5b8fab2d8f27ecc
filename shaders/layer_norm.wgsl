// LayerNorm over the last axis; one workgroup of 256 per row; statistics in f32.
// With GATED, the row normalised is SwiGLU's silu(x) * gate, computed as it is read (the
// EVA02 MLP's ffn_ln on its w1 and w2 outputs), so that product never goes to memory.
// Defines: T (x, gate), TW (gamma, beta), TY (y), GATED: bool.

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
@group(0) @binding(5) var<storage, read> gate: array<T>;      // [rows, dim] (GATED)

// Element i of the row being normalised.
fn load_x(i: u32) -> f32 {
    if (GATED) {
        return silu(f32(x[i])) * f32(gate[i]);
    }
    return f32(x[i]);
}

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
        s += load_x(base + i);
    }
    let mean = wg_sum(s, lid) / f32(p.dim);
    var q = 0.0;
    for (var i = lid; i < p.dim; i += 256u) {
        let d = load_x(base + i) - mean;
        q += d * d;
    }
    let inv = inverseSqrt(wg_sum(q, lid) / f32(p.dim) + p.eps);
    for (var i = lid; i < p.dim; i += 256u) {
        let v = (load_x(base + i) - mean) * inv;
        y[base + i] = TY(v * f32(gamma[i]) + f32(beta[i]));
    }
}
