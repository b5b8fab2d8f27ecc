// rows8_broadcast.wgsl's functions where rows are not shared (no subgroups, or not 8
// wide): rows8_can_share is false, so kernels keep their shared reads and never call
// rows8_broadcast, which is here only so that they compile.

fn rows8_can_share(lid: vec3<u32>) -> bool {
    return false;
}

fn rows8_broadcast(mine: f32) -> array<vec4<f32>, 2> {
    return array<vec4<f32>, 2>(vec4<f32>(mine), vec4<f32>(mine));
}

fn rows8_max(v: vec4<f32>) -> vec4<f32> {
    return v;
}
