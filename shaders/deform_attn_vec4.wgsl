// deform_attn.wgsl's value read four channels at a time through a read4 part (V4,
// widen4), and the output written as vec4. Needs both tensors 16-byte aligned and e a
// multiple of 4 (deform_attn.rs checks; HEAD_DIM is a multiple of 4).

@group(0) @binding(1) var<storage, read> value: array<V4>;           // rows of heads * HEAD_DIM at p.val, / 4
@group(0) @binding(5) var<storage, read_write> out: array<vec4<T>>;  // [nq, heads * HEAD_DIM / 4]

// Elements e..e+3 (e a multiple of 4).
fn load4(e: u32) -> vec4<f32> {
    return widen4(value[e / 4u]);
}

fn store4(e: u32, v: vec4<f32>) {
    out[e / 4u] = vec4<T>(v);
}
