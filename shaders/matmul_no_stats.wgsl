// matmul writing no statistics of its output rows (see matmul_stats.wgsl).
fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {}
