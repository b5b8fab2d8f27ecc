// group_norm.wgsl's kernel one element at a time: any H W, any alignment.

@group(0) @binding(1) var<storage, read> x: array<T>;         // [C, HW]
@group(0) @binding(4) var<storage, read_write> y: array<T>;   // [C, HW]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.x;
    let per = p.channels / p.groups;
    let n = per * p.hw;
    let base = g * n;
    var s = 0.0;
    for (var i = lid; i < n; i += 256u) {
        s += f32(x[base + i]);
    }
    let mean = wg_sum(s, lid) / f32(n);
    var q = 0.0;
    for (var i = lid; i < n; i += 256u) {
        let d = f32(x[base + i]) - mean;
        q += d * d;
    }
    let inv = inverseSqrt(wg_sum(q, lid) / f32(n) + p.eps);
    for (var i = lid; i < n; i += 256u) {
        let c = g * per + i / p.hw;
        let v = (f32(x[base + i]) - mean) * inv * f32(gamma[c]) + f32(beta[c]);
        y[base + i] = T(activate(v, ACT));
    }
}
