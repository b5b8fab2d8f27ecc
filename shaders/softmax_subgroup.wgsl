// Softmax over the last axis of softmax(x * scale), one row per subgroup: the
// subgroup's invocations take every SG-th element and reduce with subgroupMax and
// subgroupAdd, no workgroup barrier (softmax.wgsl's kernel takes 20 per row); f32.
// Needs SUBGROUP. Follows softmax.wgsl (its Params and bindings). Defines: T (x), TY (y).
// Grid as layer_norm_subgroup.wgsl's.

@compute @workgroup_size(64)
fn main_sg(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) nsg: u32,
           @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg: u32) {
    let row = flat_group(wid, nwg) * nsg + sid;
    // A surplus subgroup runs on row 0 and writes nothing (see layer_norm_subgroup.wgsl).
    let live = row < p.rows;
    let base = select(0u, row, live) * p.cols;
    var m = -3.4e38;
    for (var i = lane; i < p.cols; i += sg) {
        m = max(m, f32(x[base + i]) * p.scale);
    }
    m = subgroupMax(m);
    var s = 0.0;
    for (var i = lane; i < p.cols; i += sg) {
        s += exp(f32(x[base + i]) * p.scale - m);
    }
    let inv = 1.0 / subgroupAdd(s);
    if (live) {
        for (var i = lane; i < p.cols; i += sg) {
            y[base + i] = TY(exp(f32(x[base + i]) * p.scale - m) * inv);
        }
    }
}
