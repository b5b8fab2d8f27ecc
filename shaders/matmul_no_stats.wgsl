// matmul writing no statistics of its output rows (see matmul_stats.wgsl).
fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {}
fn keep_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32, at: u32) {}
fn end_block(batch: u32, m0: u32, n0: u32, t: u32, wg: u32) {}
