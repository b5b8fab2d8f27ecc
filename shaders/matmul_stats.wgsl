// matmul on the tiled or cooperative core writing partial statistics of its output rows,
// so that the GEMM reading this output can LayerNorm its rows without a pass of its own
// over them (matmul_norm_partials.wgsl): for row m and the workgroup's 64-column tile j
// (wid.x), the mean of y[m, 64 j .. 64 j + 64) as stored (f32 of TY) and the sum of its
// squared deviations from that mean (M2), two passes in f32: on the tiled core over the
// values the invocations hold (end_tile), on the coop core over the block it keeps in
// workgroup memory as it stores it (keep_c, end_block). Each core uses its own hooks;
// the other's are dead code. Follows matmul.wgsl's parts (epilogue, dims).

// [batch, M, ceil(N / 64)] of (mean, M2)
@group(0) @binding(13) var<storage, read_write> row_partials: array<vec2<f32>>;

var<workgroup> tile_sums: array<f32, 512>;  // [row of the block][lx]
var<workgroup> tile_means: array<f32, 64>;  // [row of the block]

// The stored value of output (m, n), 0 out of range.
fn stored(batch: u32, m: u32, n: u32, acc: f32, pair: f32, d: vec3<u32>) -> f32 {
    if (m < d.x && n < d.y) {
        return as_stored(epilogue(batch, m, n, acc, pair), Y_HALF);
    }
    return 0.0;
}

fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {
    let d = dims();
    // The stored values of this invocation's 8x8 block, four columns at a time (acc[2 r +
    // h] holds row 8 ly + r, columns 8 lx + 4 h ..), 0 out of range; `inside[h]` marks
    // the columns in range. Components by name, not by index: llvmpipe spills arrays it
    // indexes by a variable.
    var y: array<vec4<f32>, 16>;
    var inside: array<vec4<bool>, 2>;
    for (var h = 0u; h < 2u; h++) {
        let n = n0 + 8u * lid.x + 4u * h;
        inside[h] = vec4<u32>(n, n + 1u, n + 2u, n + 3u) < vec4<u32>(d.y);
    }
    for (var r = 0u; r < 8u; r++) {
        let m = m0 + 8u * lid.y + r;
        for (var h = 0u; h < 2u; h++) {
            let n = n0 + 8u * lid.x + 4u * h;
            let a = acc[2u * r + h];
            y[2u * r + h] = vec4<f32>(stored(batch, m, n, a.x, a.y, d),
                                      stored(batch, m, n + 1u, a.y, a.x, d),
                                      stored(batch, m, n + 2u, a.z, a.w, d),
                                      stored(batch, m, n + 3u, a.w, a.z, d));
        }
    }
    let t = lid.y * 8u + lid.x;
    let cols = min(64u, d.y - n0);
    for (var r = 0u; r < 8u; r++) {
        tile_sums[(8u * lid.y + r) * 8u + lid.x] = dot(y[2u * r] + y[2u * r + 1u], vec4<f32>(1.0));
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
        let mu = vec4<f32>(tile_means[8u * lid.y + r]);
        let lo = select(vec4<f32>(), y[2u * r] - mu, inside[0]);
        let hi = select(vec4<f32>(), y[2u * r + 1u] - mu, inside[1]);
        tile_sums[(8u * lid.y + r) * 8u + lid.x] = dot(lo, lo) + dot(hi, hi);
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

// The coop core's block as stored, [row][column] of 64 x 64, 0 out of range.
var<workgroup> coop_kept: array<f32, 4096>;

fn keep_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32, at: u32) {
    coop_kept[at] = stored(batch, m, n, acc, pair, dims());
}

fn end_block(batch: u32, m0: u32, n0: u32, t: u32, wg: u32) {
    // The core's last barrier follows its last keep_c: the whole block is in coop_kept.
    let d = dims();
    let cols = min(64u, d.y - n0);
    for (var r = t; r < 64u; r += wg) {
        let m = m0 + r;
        if (m >= d.x) {
            break;
        }
        var sum = 0.0;
        for (var c = 0u; c < cols; c++) {
            sum += coop_kept[r * 64u + c];
        }
        let mean = sum / f32(cols);
        var m2 = 0.0;
        for (var c = 0u; c < cols; c++) {
            let e = coop_kept[r * 64u + c] - mean;
            m2 += e * e;
        }
        row_partials[(batch * d.x + m) * ((d.y + 63u) / 64u) + n0 / 64u] = vec2<f32>(mean, m2);
    }
}
