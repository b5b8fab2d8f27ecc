// group_norm.wgsl's kernel four elements at a time: x through a read4 part (V4, widen4),
// y as vec4, one gamma and beta per four (HW a multiple of 4, so the four share a
// channel). Every tensor starts 16-byte aligned (group_norm.rs checks). Same statistics,
// in f32, two passes.

@group(0) @binding(1) var<storage, read> x: array<V4>;            // [C, HW / 4]
@group(0) @binding(4) var<storage, read_write> y: array<vec4<T>>; // [C, HW / 4]

@compute @workgroup_size(256)
fn main_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.x;
    let per = p.channels / p.groups;
    let hw4 = p.hw / 4u;
    let n4 = per * hw4;
    let base = g * n4;
    var s = vec4<f32>(0.0);
    for (var i = lid; i < n4; i += 256u) {
        s += widen4(x[base + i]);
    }
    let n = f32(4u * n4);
    let mean = wg_sum(sum4(s), lid) / n;
    var q = vec4<f32>(0.0);
    for (var i = lid; i < n4; i += 256u) {
        let d = widen4(x[base + i]) - mean;
        q += d * d;
    }
    let inv = inverseSqrt(wg_sum(sum4(q), lid) / n + p.eps);
    for (var i = lid; i < n4; i += 256u) {
        let c = g * per + i / hw4;
        let v = (widen4(x[base + i]) - mean) * inv * f32(gamma[c]) + f32(beta[c]);
        let a = vec4<f32>(activate(v.x, ACT), activate(v.y, ACT), activate(v.z, ACT),
                          activate(v.w, ACT));
        y[base + i] = vec4<T>(a);
    }
}
