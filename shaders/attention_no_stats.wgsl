// The attention kernels without row statistics (attention_stats.wgsl's counterpart).
const HAS_STATS: bool = false;

fn put_stats(i: u32, head: u32, s: vec2<f32>) {}
