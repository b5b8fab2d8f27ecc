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
