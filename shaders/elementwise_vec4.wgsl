// elementwise.wgsl's op, four elements an invocation: a and b (of one dtype, TA = TB)
// through a read4 part (V4, widen4), y as vec4. n and nb are multiples of 4 and every
// tensor starts 16-byte aligned (elementwise.rs checks).

@group(0) @binding(1) var<storage, read> a: array<V4>;              // [n / 4]
@group(0) @binding(2) var<storage, read> b: array<V4>;              // [nb / 4]
@group(0) @binding(3) var<storage, read_write> y: array<vec4<TY>>;  // [n / 4]

@compute @workgroup_size(256)
fn main_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.n / 4u) {
        return;
    }
    let x = widen4(a[i]);
    var v = vec4<f32>(0.0);
    if (OP >= OP_ADD) {
        v = widen4(b[i % (p.nb / 4u)]);
    }
    let r = vec4<f32>(apply(x.x, v.x), apply(x.y, v.y), apply(x.z, v.z), apply(x.w, v.w));
    y[i] = vec4<TY>(r);
}
