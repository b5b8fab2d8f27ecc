// layer_norm_subgroup.wgsl's kernel with each row held in workgroup memory: the first
// statistics pass reads x (and the gate, computing SwiGLU's product) once, element by
// element in main_sg's order, and keeps every value; the second pass and the output pass
// read them back. x is read once where main_sg reads it three times (and computes silu
// three times). Each lane reads back only the elements it wrote, so no barrier is needed.
// The values, their order and every operation on them are main_sg's, so every output is
// bit for bit main_sg's.
// Follows layer_norm.wgsl (its Params, bindings and load_x).
// Defines: T (x, gate), TW (gamma, beta), TY (y), GATED: bool; WG, invocations per
// workgroup (a multiple of the largest subgroup size); HELD, the f32 held per workgroup:
// one row of dim per subgroup at the smallest subgroup size (layer_norm.rs checks it fits).
// Grid: enough workgroups for one row per subgroup at the largest subgroup size.

var<workgroup> held: array<f32, HELD>; // [subgroup][dim]

// (mean, 1 / sqrt(var + eps)) of the row at `base`, as sg_row_stats computes them, each
// element read once and kept at held[h + i]. Call from uniform control flow.
fn held_row_stats(base: u32, h: u32, lane: u32, sg: u32) -> vec2<f32> {
    var s = 0.0;
    for (var i = lane; i < p.dim; i += sg) {
        let v = load_x(base + i);
        held[h + i] = v;
        s += v;
    }
    let mean = subgroupAdd(s) / f32(p.dim);
    var q = 0.0;
    for (var i = lane; i < p.dim; i += sg) {
        let d = held[h + i] - mean;
        q += d * d;
    }
    return vec2<f32>(mean, inverseSqrt(subgroupAdd(q) / f32(p.dim) + p.eps));
}

@compute @workgroup_size(WG)
fn main_held(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) nsg: u32,
             @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg: u32) {
    let row = flat_group(wid, nwg) * nsg + sid;
    // A surplus subgroup runs on row 0 and writes nothing, as in main_sg.
    let live = row < p.rows;
    let base = select(0u, row, live) * p.dim;
    let h = sid * p.dim;
    let st = held_row_stats(base, h, lane, sg);
    if (live) {
        for (var i = lane; i < p.dim; i += sg) {
            let v = (held[h + i] - st.x) * st.y;
            y[base + i] = TY(v * f32(gamma[i]) + f32(beta[i]));
        }
    }
}
