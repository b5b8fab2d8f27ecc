// Four-at-a-time reads of an f16 tensor as two u32 words, decoded with integer
// arithmetic (ops::reads::Reads::F16Words, on CPU adapters): lavapipe loads a storage
// buffer one component per invocation at a time, so four f16 are two loads where
// vec4<f16> is four, and the decode costs less than the loads it saves. (naga 30 turns
// bitcast<vec2<f16>>(u32) into an f32 bitcast, hence the integer decode.)
// Defines for the kernel that takes this part: V4, the element a binding read four at a
// time is declared with, and widen4, its four values in f32. read4_vec4.wgsl is the
// other flavour.

alias V4 = vec2<u32>;

fn widen4(w: V4) -> vec4<f32> {
    return vec4<f32>(f16_bits_to_f32(w.x), f16_bits_to_f32(w.x >> 16u),
                     f16_bits_to_f32(w.y), f16_bits_to_f32(w.y >> 16u));
}

// The f16 whose bits are h's low 16, exactly: normal, subnormal, zero, inf and NaN.
fn f16_bits_to_f32(h: u32) -> f32 {
    let mag = h & 0x7fffu;
    let normal = bitcast<f32>((mag << 13u) + 0x38000000u); // exponent rebased by 127 - 15
    let sub = f32(mag) * 5.9604645e-8;                     // mag * 2^-24, exact
    let special = bitcast<f32>(0x7f800000u | ((mag & 0x3ffu) << 13u));
    let v = select(select(normal, sub, mag < 0x400u), special, mag >= 0x7c00u);
    return bitcast<f32>(bitcast<u32>(v) | ((h & 0x8000u) << 16u));
}
