// resize.wgsl's kernel four outputs per invocation: the four neighbours along y's
// contiguous axis (x, or the channels with TOKENS), written as one vec4. Each output is
// resize.wgsl's `value`, so every bit is main's; the index arithmetic is done once per
// four. Needs that axis (Wo, or C with TOKENS) a multiple of 4 and y 16-byte aligned
// (resize.rs picks it only then). Follows resize.wgsl.

@group(0) @binding(3) var<storage, read_write> y4: array<vec4<TY>>;  // y as vec4

@compute @workgroup_size(256)
fn main4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let q = flat_group(wid, nwg) * 256u + lid;
    if (q >= p.c * p.ho * p.wo / 4u) {
        return;
    }
    let at = coords(4u * q);
    var v: vec4<f32>;
    for (var j = 0u; j < 4u; j++) {
        if (TOKENS) {
            v[j] = value(at.x + j, at.y, at.z);
        } else {
            v[j] = value(at.x, at.y + j, at.z);
        }
    }
    y4[q] = vec4<TY>(v);
}
