// matmul on the tiled core writing partial statistics of its output rows, so that the
// GEMM reading this output can LayerNorm its rows without a pass of its own over them
// (matmul_norm_partials.wgsl): for row m and the workgroup's 64-column tile j (wid.x),
// the mean of y[m, 64 j .. 64 j + 64) as stored (f32 of TY) and the sum of its squared
// deviations from that mean (M2), two passes in f32 over the values the invocations hold.
// Follows matmul.wgsl's parts (epilogue, dims).

// [batch, M, ceil(N / 64)] of (mean, M2)
@group(0) @binding(13) var<storage, read_write> row_partials: array<vec2<f32>>;

var<workgroup> tile_sums: array<f32, 512>;  // [row of the block][lx]
var<workgroup> tile_means: array<f32, 64>;  // [row of the block]

fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {
    let d = dims();
    // The stored values of this invocation's 8x8 block (acc[2 r + h] holds row 8 ly + r,
    // columns 8 lx + 4 h ..), 0 out of range; `inside` says which columns count.
    var y = acc;
    for (var r = 0u; r < 8u; r++) {
        let m = m0 + 8u * lid.y + r;
        for (var i = 0u; i < 8u; i++) {
            let n = n0 + 8u * lid.x + i;
            let a = acc[2u * r + i / 4u];
            var v = 0.0;
            if (m < d.x && n < d.y) {
                v = f32(TY(epilogue(batch, m, n, a[i % 4u], a[(i % 4u) ^ 1u])));
            }
            y[2u * r + i / 4u][i % 4u] = v;
        }
    }
    let t = lid.y * 8u + lid.x;
    let cols = min(64u, d.y - n0);
    for (var r = 0u; r < 8u; r++) {
        let v = y[2u * r] + y[2u * r + 1u];
        tile_sums[(8u * lid.y + r) * 8u + lid.x] = v.x + v.y + v.z + v.w;
    }
    workgroupBarrier();
    var sum = 0.0;
    for (var j = 0u; j < 8u; j++) {
        sum += tile_sums[t * 8u + j];
    }
    let mean = sum / f32(cols);
    tile_means[t] = mean;
    workgroupBarrier();
    for (var r = 0u; r < 8u; r++) {
        let mu = tile_means[8u * lid.y + r];
        var q = 0.0;
        for (var i = 0u; i < 8u; i++) {
            if (n0 + 8u * lid.x + i < d.y) {
                let e = y[2u * r + i / 4u][i % 4u] - mu;
                q += e * e;
            }
        }
        tile_sums[(8u * lid.y + r) * 8u + lid.x] = q;
    }
    workgroupBarrier();
    var m2 = 0.0;
    for (var j = 0u; j < 8u; j++) {
        m2 += tile_sums[t * 8u + j];
    }
    let m = m0 + t;
    if (m < d.x) {
        row_partials[(batch * d.x + m) * ((d.y + 63u) / 64u) + n0 / 64u] = vec2<f32>(mean, m2);
    }
}
