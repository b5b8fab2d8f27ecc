// LayerNorm over the last axis, one row per subgroup, four elements at a time, with the
// row held in registers: x (and gate) are read from memory once, where
// layer_norm_subgroup.wgsl reads them on each of its three passes. Statistics in f32,
// two passes over the held row as the CPU reference.
// Follows a read4 part (V4, widen4) for x and gate; gamma and beta are read as vec4<TW>.
// Needs SUBGROUP, dim a multiple of 4, every tensor 16-byte aligned, and
// CACHE * 4 * (the subgroup size) >= dim (layer_norm.rs sizes CACHE from the adapter's
// least subgroup size).
// Defines: T (x, gate), TW (gamma, beta), TY (y), GATED: bool, CACHE: vec4 per lane,
// ROWS: rows per subgroup, which read gamma and beta once.
// Grid: enough workgroups of 64 for ROWS rows per subgroup at the adapter's largest
// subgroup size; surplus subgroups write nothing.

struct Params {
    rows: u32,
    dim: u32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<V4>;              // [rows, dim / 4]
@group(0) @binding(2) var<storage, read> gamma: array<vec4<TW>>;    // [dim / 4]
@group(0) @binding(3) var<storage, read> beta: array<vec4<TW>>;     // [dim / 4]
@group(0) @binding(4) var<storage, read_write> y: array<vec4<TY>>;  // [rows, dim / 4]
@group(0) @binding(5) var<storage, read> gate: array<V4>;           // [rows, dim / 4] (GATED)

// Four elements of the row being normalised, from vec4 i.
fn load_x4(i: u32) -> vec4<f32> {
    let a = widen4(x[i]);
    if (GATED) {
        return vec4<f32>(silu(a.x), silu(a.y), silu(a.z), silu(a.w)) * widen4(gate[i]);
    }
    return a;
}

@compute @workgroup_size(64)
fn main_rows4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) nsg: u32,
              @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg: u32) {
    let n4 = p.dim / 4u;
    // gamma and beta, held for the subgroup's ROWS rows.
    var g: array<vec4<f32>, CACHE>;
    var b: array<vec4<f32>, CACHE>;
    for (var k = 0u; k < CACHE; k++) {
        let i = lane + k * sg;
        if (i < n4) {
            g[k] = vec4<f32>(gamma[i]);
            b[k] = vec4<f32>(beta[i]);
        }
    }
    let first = (flat_group(wid, nwg) * nsg + sid) * ROWS;
    for (var r = 0u; r < ROWS; r++) {
        let row = first + r;
        // A subgroup past the last row runs on row 0 and writes nothing: every
        // invocation of a subgroup stays in the same control flow for its subgroupAdds.
        let live = row < p.rows;
        let base = select(0u, row, live) * n4;
        var held: array<vec4<f32>, CACHE>;
        var s = vec4<f32>(0.0);
        for (var k = 0u; k < CACHE; k++) {
            let i = lane + k * sg;
            if (i < n4) {
                held[k] = load_x4(base + i);
                s += held[k];
            }
        }
        let mean = subgroupAdd(sum4(s)) / f32(p.dim);
        var q = vec4<f32>(0.0);
        for (var k = 0u; k < CACHE; k++) {
            if (lane + k * sg < n4) {
                let d = held[k] - mean;
                q += d * d;
            }
        }
        let inv = inverseSqrt(subgroupAdd(sum4(q)) / f32(p.dim) + p.eps);
        if (live) {
            for (var k = 0u; k < CACHE; k++) {
                let i = lane + k * sg;
                if (i < n4) {
                    y[base + i] = vec4<TY>((held[k] - mean) * inv * g[k] + b[k]);
                }
            }
        }
    }
}
