// Cosine similarity of every row of x with each of a few vectors v, in f32:
// y[r, j] = x_r . v_j / (max(|x_r|, 1e-12) * max(|v_j|, 1e-12))   (F.normalize's eps).
// Then common.wgsl's unary op THEN on each (OP_CAST: none), with `scale`; or, with
// SOFTMAX, softmax(y * scale) over each row's nv values, one invocation a row.
// One invocation per (r, j). Defines: CHANNELS_FIRST: bool (x is stored [dim, rows], as a
// [C, H, W] map's pixels); OUT_MAPS: bool (y is stored [nv, rows]); PAIR: bool (x2 too,
// its outputs after x's); THEN: u32; T (x, x2), TV (v).

struct Params {
    rows: u32,
    nv: u32,
    dim: u32,
    scale: f32,  // THEN's factor (OP_SCALE), or the softmax's
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;          // [rows, dim] or [dim, rows]
@group(0) @binding(2) var<storage, read> v: array<TV>;         // [nv, dim]
@group(0) @binding(3) var<storage, read_write> y: array<f32>;  // [rows, nv] or [nv, rows], twice with PAIR
@group(0) @binding(4) var<storage, read> x2: array<T>;         // as x, with PAIR

// Element k of x, or of x2 where `second`.
fn x_at(second: bool, k: u32) -> f32 {
    if (PAIR && second) {
        return f32(x2[k]);
    }
    return f32(x[k]);
}

// The cosine of x's (x2's where `second`) row r with v's row j.
fn cosine(second: bool, r: u32, j: u32) -> f32 {
    var dot = 0.0;
    var xx = 0.0;
    var vv = 0.0;
    for (var d = 0u; d < p.dim; d++) {
        var a = x_at(second, r * p.dim + d);
        if (CHANNELS_FIRST) {
            a = x_at(second, d * p.rows + r);
        }
        let b = f32(v[j * p.dim + d]);
        dot += a * b;
        xx += a * a;
        vv += b * b;
    }
    return dot / (max(sqrt(xx), 1e-12) * max(sqrt(vv), 1e-12));
}

// Where (r, j) is stored.
fn out_at(r: u32, j: u32) -> u32 {
    return select(r * p.nv + j, j * p.rows + r, OUT_MAPS);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (SOFTMAX) {
        // Row i: the scaled cosines stored, then their exponentials, then normalised.
        if (i >= p.rows) {
            return;
        }
        var m = -3.4e38;
        for (var j = 0u; j < p.nv; j++) {
            let s = cosine(false, i, j) * p.scale;
            y[out_at(i, j)] = s;
            m = max(m, s);
        }
        var sum = 0.0;
        for (var j = 0u; j < p.nv; j++) {
            let e = exp(y[out_at(i, j)] - m);
            y[out_at(i, j)] = e;
            sum += e;
        }
        let inv = 1.0 / sum;
        for (var j = 0u; j < p.nv; j++) {
            y[out_at(i, j)] *= inv;
        }
        return;
    }
    let per = p.rows * p.nv;
    if (i >= select(1u, 2u, PAIR) * per) {
        return;
    }
    let second = i >= per;
    let k = i % per;
    let r = k / p.nv;
    let j = k % p.nv;
    y[select(0u, per, second) + out_at(r, j)] = unary_op(cosine(second, r, j), THEN, p.scale);
}
