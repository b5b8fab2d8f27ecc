// deform_attn.wgsl's value and output, one element at a time: any dtype, any alignment.

@group(0) @binding(1) var<storage, read> value: array<T>;     // rows of heads * HEAD_DIM at p.val
@group(0) @binding(5) var<storage, read_write> out: array<T>; // [nq, heads * HEAD_DIM]

// Elements e..e+3.
fn load4(e: u32) -> vec4<f32> {
    return vec4<f32>(f32(value[e]), f32(value[e + 1u]), f32(value[e + 2u]), f32(value[e + 3u]));
}

fn store4(e: u32, v: vec4<f32>) {
    out[e] = T(v.x);
    out[e + 1u] = T(v.y);
    out[e + 2u] = T(v.z);
    out[e + 3u] = T(v.w);
}
