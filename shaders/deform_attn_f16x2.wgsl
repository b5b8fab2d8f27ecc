// deform_attn.wgsl's f16 value read as u32 words (f16_words.wgsl): four channels are one
// vec2<u32> load. The output, a 48th of the traffic at 3 levels x 4 points, is written
// as vec4<f16>. Needs both tensors 8-byte aligned and e a multiple of 4 (deform_attn.rs
// checks; HEAD_DIM is a multiple of 4).

@group(0) @binding(1) var<storage, read> value: array<vec2<u32>>;     // [sum H_l W_l, heads * HEAD_DIM / 4]
@group(0) @binding(5) var<storage, read_write> out: array<vec4<f16>>; // [nq, heads * HEAD_DIM / 4]

// Elements e..e+3 (e a multiple of 4).
fn load4(e: u32) -> vec4<f32> {
    return f16x4_to_f32(value[e / 4u]);
}

fn store4(e: u32, v: vec4<f32>) {
    out[e / 4u] = vec4<f16>(v);
}
