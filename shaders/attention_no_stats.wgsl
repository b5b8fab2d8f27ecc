// The attention kernels without row statistics (attention_stats.wgsl's counterpart).
const HAS_STATS: bool = false;

fn put_stats(i: u32, head: u32, s: vec2<f32>) {}

fn stored_q(x: f32) -> f32 {
    return x;
}

fn stored_q4(x: vec4<f32>) -> vec4<f32> {
    return x;
}
