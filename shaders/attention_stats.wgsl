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

// x as o stores it (TQ), for the statistics. Where TQ is f16 the rounding is done on the
// bits (to nearest even, for values in f16's normal range), because a compiler may fold
// f32(f16(x)) back to x (Mesa 26's does), which would leave statistics of the values
// before their rounding.
fn stored_q(x: f32) -> f32 {
    if (!Q_HALF) {
        return x;
    }
    let b = bitcast<u32>(x);
    return bitcast<f32>((b + 0xfffu + ((b >> 13u) & 1u)) & 0xffffe000u);
}

fn stored_q4(x: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(stored_q(x.x), stored_q(x.y), stored_q(x.z), stored_q(x.w));
}
