// matmul_norm.wgsl's statistics from the partials the GEMM that wrote A left
// (matmul_stats.wgsl): row m's (mean, M2) of each 64-column tile, combined in tile order
// by the pairwise update (Chan et al.): with n the count so far, n_j the tile's,
//   delta = mean_j - mean, mean += delta n_j / (n + n_j),
//   M2 += M2_j + delta^2 n n_j / (n + n_j);
// the variance is M2 / K. A shared by every batch (a_bs 0: a stacked Linear's planes)
// reads batch 0's.

// [batch, M, ceil(K / 64)] of (mean, M2)
@group(0) @binding(14) var<storage, read> norm_partials: array<vec2<f32>>;

fn row_moments(batch: u32, m: u32) -> vec2<f32> {
    let tiles = (p.k + 63u) / 64u;
    let base = (select(batch, 0u, p.a_bs == 0u) * p.m + m) * tiles;
    var count = 0.0;
    var mean = 0.0;
    var m2 = 0.0;
    for (var j = 0u; j < tiles; j++) {
        let s = norm_partials[base + j];
        let nj = f32(min(64u, p.k - 64u * j));
        let total = count + nj;
        let delta = s.x - mean;
        mean += delta * (nj / total);
        m2 += s.y + delta * delta * (count * nj / total);
        count = total;
    }
    return vec2<f32>(mean, m2 / f32(p.k));
}
