// LayerNorm over the last axis, one row per subgroup: the subgroup's invocations take
// every SG-th element of the row and reduce with subgroupAdd, so there is no workgroup
// barrier at all (layer_norm.wgsl's kernel takes 20 per row). Statistics in f32, two
// passes over the row as the CPU reference. Needs SUBGROUP.
// Follows layer_norm.wgsl (its Params, bindings and load_x; its own kernel stays unused
// here).
// Defines: T (x), TW (gamma, beta), TY (y). Grid: enough workgroups of 64 for one row
// per subgroup at the adapter's largest subgroup size; surplus subgroups write nothing.

// (mean, 1 / sqrt(var + eps)) of the row at `base`, two passes in f32, lane l summing
// the elements l, l + sg, ... in turn: the statistics of both subgroup kernels
// (main_sg, and main_sg4 in layer_norm_vec4.wgsl). Call from uniform control flow.
fn sg_row_stats(base: u32, lane: u32, sg: u32) -> vec2<f32> {
    var s = 0.0;
    for (var i = lane; i < p.dim; i += sg) {
        s += load_x(base + i);
    }
    let mean = subgroupAdd(s) / f32(p.dim);
    var q = 0.0;
    for (var i = lane; i < p.dim; i += sg) {
        let d = load_x(base + i) - mean;
        q += d * d;
    }
    return vec2<f32>(mean, inverseSqrt(subgroupAdd(q) / f32(p.dim) + p.eps));
}

@compute @workgroup_size(64)
fn main_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) nsg: u32,
           @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg: u32) {
    let row = flat_group(wid, nwg) * nsg + sid;
    // A surplus subgroup runs on row 0 and writes nothing: every invocation of a
    // subgroup stays in the same control flow for its subgroupAdds.
    let live = row < p.rows;
    let base = select(0u, row, live) * p.dim;
    let st = sg_row_stats(base, lane, sg);
    let mean = st.x;
    let inv = st.y;
    if (live) {
        for (var i = lane; i < p.dim; i += sg) {
            let v = (load_x(base + i) - mean) * inv;
            y[base + i] = TY(v * f32(gamma[i]) + f32(beta[i]));
        }
    }
}
