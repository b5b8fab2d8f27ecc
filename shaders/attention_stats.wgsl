// The attention kernels' row statistics for the GEMM that normalises their output as it
// reads it (matmul_norm_partials.wgsl): for query i and head h (a 64-column tile of the
// output, HEAD_DIM = 64), the mean of o[i, 64 h .. 64 h + 64) as stored (f32 of TQ) and
// the sum of its squared deviations from that mean (M2), in f32.
const HAS_STATS: bool = true;

// [nq, heads] of (mean, M2)
@group(0) @binding(6) var<storage, read_write> row_partials: array<vec2<f32>>;

fn put_stats(i: u32, head: u32, s: vec2<f32>) {
    row_partials[i * p.heads + head] = s;
}

// x as o stores it (TQ), for the statistics (common.wgsl's `as_stored`: a cast back
// and forth may be folded away, which would leave statistics of the values before their
// rounding).
fn stored_q(x: f32) -> f32 {
    return as_stored(x, Q_HALF);
}

fn stored_q4(x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(stored_q(x.x), stored_q(x.y), stored_q(x.z), stored_q(x.w));
}
