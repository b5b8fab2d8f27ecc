// Four-at-a-time reads as vec4 of the tensor's own element type T (ops::reads::Reads::Vec4):
// V4 and widen4 as read4_f16_words.wgsl declares them.

alias V4 = vec4<T>;

fn widen4(v: V4) -> vec4<f32> {
    return vec4<f32>(v);
}
