// GEMM core shared by matmul, conv2d and conv_transpose: C[batch] = A[batch] @ B[batch].
// The including kernel defines how operands are addressed:
//   fn dims() -> vec3<u32>                       // (M, N, K)
//   fn load_a(batch: u32, m: u32, k: u32) -> f32 // called only in range
//   fn load_b(batch: u32, k: u32, n: u32) -> f32 // called only in range
//   fn store_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32) // epilogue, called only
//                                                // in range; `pair` is the accumulator of
//                                                // column n ^ 1 (RoPE's partner) where the
//                                                // core has it (tiled, coop), else 0 (plain)
//   const BIAS_ROWS: bool, BIAS_COLS: bool       // the kernel's bias is per row of C, or per
//                                                // column (at most one of them)
//   fn bias_of(batch: u32, i: u32) -> f32        // that bias of row or column i, called
//                                                // only in range
// Every core adds the bias to its accumulators (and to `pair`) itself, before store_c,
// keep_c and end_tile see them: the tiled core once per row or column of its block, not
// once per output (on Mesa 22.3's llvmpipe those loads in the epilogue took about a
// quarter of a biased GEMM's time).
//   const B_ALONG_K: bool                        // B is contiguous along k (else along n)
//   alias WTA, WTB                               // the tiled core's workgroup tile types,
//                                                // f16 where the operand's loads are f16
//                                                // values as stored, else f32
//                                                // (Variant::source)
//   const VEC_A: bool, VEC_B: bool               // the tiled and coop cores read A, B four
//                                                // at a time, through:
//   fn load_a4(batch: u32, m: u32, k: u32) -> vec4<f32>  // A[m, k..k+4]; k % 4 == 0
//   fn load_b4(batch: u32, k: u32, n: u32) -> vec4<f32>  // B[k..k+4, n] if B_ALONG_K,
//                                                // else B[k, n..n+4]; n % 4 == 0
// load_a4 and load_b4 are called only with VEC_A / VEC_B, and only where all four
// elements are in range: the kernel sets VEC_A only where K % 4 == 0, VEC_B only where
// the contiguous dim of B is a multiple of 4.
//   fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32)
//                                                // prologue: every invocation t < wg of a
//                                                // workgroup calls it once, before the
//                                                // first load_a, for the workgroup's rows
//                                                // m0..m0 + rows (m0 a multiple of rows,
//                                                // rows <= 64); a workgroup barrier
//                                                // follows. Empty where A needs nothing
//                                                // (matmul's row norm fills it).
//   fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>)
//                                                // the tiled core's end: every invocation
//                                                // calls it once after its stores, with its
//                                                // accumulators (as the core holds them),
//                                                // for the 64x64 block at (m0, n0). Empty
//                                                // but where matmul writes its rows'
//                                                // statistics (matmul_stats.wgsl).
//   fn keep_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32, at: u32)
//   fn end_block(batch: u32, m0: u32, n0: u32, t: u32, wg: u32)
//                                                // the coop core's end (gemm_coop.wgsl):
//                                                // keep_c for every element of its 64x64
//                                                // block at (m0, n0), in range or not,
//                                                // `at` its row * 64 + column in the block;
//                                                // then end_block once per invocation t of
//                                                // the wg after the block's last barrier.
//                                                // Empty but in matmul_stats.wgsl.
// The batch is workgroup_id.z. Accumulation is f32.
// After this file comes rows8_none.wgsl, or rows8_broadcast.wgsl where the tiled core's
// 8-wide subgroups share their rows' A values (Variant::TiledBroadcast).

// The first column of the block of C the invocation computes (16 columns wide on the
// plain core, 64 on the others): each core sets it before its first load, so that what
// a kernel's loads read may depend on it (matmul.wgsl adds A2 to A from a column on).
var<private> block_n0: u32;

// Plain: one invocation per output element. Grid: (ceil(N/16), ceil(M/16), batch).
@compute @workgroup_size(16, 16)
fn gemm_plain(@builtin(global_invocation_id) gid: vec3<u32>,
              @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(local_invocation_index) t: u32) {
    block_n0 = wid.x * 16u;
    let d = dims();
    begin_rows(gid.z, wid.y * 16u, 16u, t, 256u);
    workgroupBarrier();
    let n = gid.x;
    let m = gid.y;
    if (m >= d.x || n >= d.y) {
        return;
    }
    var acc = 0.0;
    for (var k = 0u; k < d.z; k++) {
        acc += load_a(gid.z, m, k) * load_b(gid.z, k, n);
    }
    store_c(gid.z, m, n, with_bias(gid.z, m, n, acc, d), 0.0);
}

// Tiled: a 64x64 block of C per workgroup of 8x8 invocations. Invocation (lx, ly) holds the
// 8x8 register block at rows 8 ly + r, columns 8 lx + c, as 16 vec4 (two per row). K
// advances 16 at a time through workgroup memory, where both tiles are stored k-major as
// vec4 of WTA / WTB (f16 where the operand is f16 as stored: half the workgroup memory
// and its traffic, the same values); each k step is four vec4 loads for 16 vec4 FMAs,
// in f32.
// Grid: (ceil(N/64), ceil(M/64), batch).
const TILE_M: u32 = 64u;
const TILE_N: u32 = 64u;
const TILE_K: u32 = 16u;

var<workgroup> tile_a: array<vec4<WTA>, 256>; // [TILE_K][TILE_M / 4]
var<workgroup> tile_b: array<vec4<WTB>, 256>; // [TILE_K][TILE_N / 4]

@compute @workgroup_size(8, 8)
fn gemm_tiled(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let m0 = wid.y * TILE_M;
    begin_rows(wid.z, m0, TILE_M, lid.y * 8u + lid.x, 64u);
    workgroupBarrier();
    tiled_block(wid.z, m0, wid.x * TILE_N, lid);
}

// The tiled core's 64x64 block of C at (m0, n0), stored through the epilogue; every
// invocation of the workgroup calls it, after begin_rows and its barrier
// (matmul_tiles_norm.wgsl calls it once per block of a row of blocks). The workgroup
// tiles are free again when it returns.
fn tiled_block(batch: u32, m0: u32, n0: u32, lid: vec3<u32>) {
    block_n0 = n0;
    let d = dims();
    let t = lid.y * 8u + lid.x;
    let share = rows8_can_share(lid);
    var acc: array<vec4<f32>, 16>; // [row r][half h] = acc[2 r + h]
    for (var k0 = 0u; k0 < d.z; k0 += TILE_K) {
        if (VEC_A) {
            fill_along_k4(true, batch, m0, k0, t, d);
        } else {
            fill_a(batch, m0, k0, t, d);
        }
        if (VEC_B && B_ALONG_K) {
            fill_along_k4(false, batch, n0, k0, t, d);
        } else if (VEC_B) {
            fill_b4_along_n(batch, k0, n0, t, d);
        } else {
            fill_b(batch, k0, n0, t, d);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk++) {
            var a = array<vec4<f32>, 2>();
            if (share) {
                a = rows8_broadcast(f32(tile_a[kk * 16u + 2u * lid.y + lid.x / 4u][lid.x % 4u]));
            } else {
                a = array<vec4<f32>, 2>(vec4<f32>(tile_a[kk * 16u + 2u * lid.y]),
                                        vec4<f32>(tile_a[kk * 16u + 2u * lid.y + 1u]));
            }
            let a_lo = a[0];
            let a_hi = a[1];
            let b_lo = vec4<f32>(tile_b[kk * 16u + 2u * lid.x]);
            let b_hi = vec4<f32>(tile_b[kk * 16u + 2u * lid.x + 1u]);
            for (var r = 0u; r < 4u; r++) {
                acc[2u * r] = fma(vec4<f32>(a_lo[r]), b_lo, acc[2u * r]);
                acc[2u * r + 1u] = fma(vec4<f32>(a_lo[r]), b_hi, acc[2u * r + 1u]);
                acc[2u * r + 8u] = fma(vec4<f32>(a_hi[r]), b_lo, acc[2u * r + 8u]);
                acc[2u * r + 9u] = fma(vec4<f32>(a_hi[r]), b_hi, acc[2u * r + 9u]);
            }
        }
        workgroupBarrier();
    }
    let m = m0 + 8u * lid.y;
    let n = n0 + 8u * lid.x;
    if (BIAS_COLS) {
        let lo = vec4<f32>(bias_or_0(batch, n, d.y), bias_or_0(batch, n + 1u, d.y),
                           bias_or_0(batch, n + 2u, d.y), bias_or_0(batch, n + 3u, d.y));
        let hi = vec4<f32>(bias_or_0(batch, n + 4u, d.y), bias_or_0(batch, n + 5u, d.y),
                           bias_or_0(batch, n + 6u, d.y), bias_or_0(batch, n + 7u, d.y));
        for (var r = 0u; r < 8u; r++) {
            acc[2u * r] += lo;
            acc[2u * r + 1u] += hi;
        }
    }
    if (BIAS_ROWS) {
        for (var r = 0u; r < 8u; r++) {
            let b = vec4<f32>(bias_or_0(batch, m + r, d.x));
            acc[2u * r] += b;
            acc[2u * r + 1u] += b;
        }
    }
    store_block(batch, m, n, acc, d);
    end_tile(batch, m0, n0, lid, acc);
}

// The 8x8 block at (m, n) (acc[2 r + h]: row m + r, columns n + 4 h ..), written out row
// by row: llvmpipe does not unroll a loop over the rows with the epilogue inlined in its
// body, and an array indexed by a loop variable lives in per-lane scratch memory for the
// whole kernel, its main loop included (Mesa 22.3: a GEMM with RoPE's epilogue took 1.3
// times as long as without).
fn store_block(batch: u32, m: u32, n: u32, acc: array<vec4<f32>, 16>, d: vec3<u32>) {
    store_row2(batch, m, n, acc[0], acc[1], d);
    store_row2(batch, m + 1u, n, acc[2], acc[3], d);
    store_row2(batch, m + 2u, n, acc[4], acc[5], d);
    store_row2(batch, m + 3u, n, acc[6], acc[7], d);
    store_row2(batch, m + 4u, n, acc[8], acc[9], d);
    store_row2(batch, m + 5u, n, acc[10], acc[11], d);
    store_row2(batch, m + 6u, n, acc[12], acc[13], d);
    store_row2(batch, m + 7u, n, acc[14], acc[15], d);
}

fn store_row2(batch: u32, m: u32, n: u32, lo: vec4<f32>, hi: vec4<f32>, d: vec3<u32>) {
    store_row(batch, m, n, lo, d);
    store_row(batch, m, n + 4u, hi, d);
}

// Tile fills, scalar: each invocation writes four vec4 of the tile, 4 consecutive m (or
// n) at one k. A rows are contiguous along k, so neighbouring invocations take
// neighbouring k.
fn fill_a(batch: u32, m0: u32, k0: u32, t: u32, d: vec3<u32>) {
    for (var q = 0u; q < 4u; q++) {
        let e = t + 64u * q;
        let ak = e % TILE_K;
        let am = (e / TILE_K) * 4u;
        tile_a[ak * 16u + am / 4u] = vec4<WTA>(vec4<f32>(
            checked_a(batch, m0 + am, k0 + ak, d),
            checked_a(batch, m0 + am + 1u, k0 + ak, d),
            checked_a(batch, m0 + am + 2u, k0 + ak, d),
            checked_a(batch, m0 + am + 3u, k0 + ak, d)));
    }
}

fn fill_b(batch: u32, k0: u32, n0: u32, t: u32, d: vec3<u32>) {
    for (var q = 0u; q < 4u; q++) {
        let e = t + 64u * q;
        var bk = e / 16u;
        var bn = (e % 16u) * 4u;
        if (B_ALONG_K) {
            bk = e % TILE_K;
            bn = (e / TILE_K) * 4u;
        }
        tile_b[bk * 16u + bn / 4u] = vec4<WTB>(vec4<f32>(
            checked_b(batch, k0 + bk, n0 + bn, d),
            checked_b(batch, k0 + bk, n0 + bn + 1u, d),
            checked_b(batch, k0 + bk, n0 + bn + 2u, d),
            checked_b(batch, k0 + bk, n0 + bn + 3u, d)));
    }
}

// Tile fills, four at a time. Along k (A, and B where B_ALONG_K), invocation t loads a
// 4x4 block, tile rows 4 (t / 4) + i at k = 4 (t % 4) + j, as four vec4 along k (four
// neighbouring invocations read 16 consecutive k of one row), and stores it transposed
// into the k-major tile: tile[(k + j) * 16 + row / 4][i].
fn fill_along_k4(is_a: bool, batch: u32, row0: u32, k0: u32, t: u32, d: vec3<u32>) {
    let row = (t / 4u) * 4u;
    let kt = (t % 4u) * 4u;
    let k = k0 + kt;
    let rows = select(d.y, d.x, is_a);
    var r: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) {
        r[i] = vec4<f32>();
        if (row0 + row + i < rows && k < d.z) {
            if (is_a) {
                r[i] = load_a4(batch, row0 + row + i, k);
            } else {
                r[i] = load_b4(batch, k, row0 + row + i);
            }
        }
    }
    for (var j = 0u; j < 4u; j++) {
        let v = vec4<f32>(r[0][j], r[1][j], r[2][j], r[3][j]);
        if (is_a) {
            tile_a[(kt + j) * 16u + row / 4u] = vec4<WTA>(v);
        } else {
            tile_b[(kt + j) * 16u + row / 4u] = vec4<WTB>(v);
        }
    }
}

// Along n, a B tile row is 16 vec4 and each invocation loads four of them as they are.
fn fill_b4_along_n(batch: u32, k0: u32, n0: u32, t: u32, d: vec3<u32>) {
    for (var q = 0u; q < 4u; q++) {
        let e = t + 64u * q;
        let bk = e / 16u;
        let bn = (e % 16u) * 4u;
        var v = vec4<f32>();
        if (k0 + bk < d.z && n0 + bn < d.y) {
            v = load_b4(batch, k0 + bk, n0 + bn);
        }
        tile_b[bk * 16u + bn / 4u] = vec4<WTB>(v);
    }
}

// v plus the bias of output (m, n), where the kernel has one and (m, n) is in range.
fn with_bias(batch: u32, m: u32, n: u32, v: f32, d: vec3<u32>) -> f32 {
    if (BIAS_ROWS && m < d.x) {
        return v + bias_of(batch, m);
    }
    if (BIAS_COLS && n < d.y) {
        return v + bias_of(batch, n);
    }
    return v;
}

// The bias of row or column i, 0 at i >= end (past the edge, never stored).
fn bias_or_0(batch: u32, i: u32, end: u32) -> f32 {
    if (i < end) {
        return bias_of(batch, i);
    }
    return 0.0;
}

fn checked_a(batch: u32, m: u32, k: u32, d: vec3<u32>) -> f32 {
    if (m < d.x && k < d.z) {
        return load_a(batch, m, k);
    }
    return 0.0;
}

fn checked_b(batch: u32, k: u32, n: u32, d: vec3<u32>) -> f32 {
    if (k < d.z && n < d.y) {
        return load_b(batch, k, n);
    }
    return 0.0;
}

// Stores the in-range part of four consecutive outputs of row m.
fn store_row(batch: u32, m: u32, n: u32, v: vec4<f32>, d: vec3<u32>) {
    if (m >= d.x) {
        return;
    }
    // n is a multiple of 4: the pairs (n, n + 1) and (n + 2, n + 3) are both here.
    if (n < d.y) { store_c(batch, m, n, v.x, v.y); }
    if (n + 1u < d.y) { store_c(batch, m, n + 1u, v.y, v.x); }
    if (n + 2u < d.y) { store_c(batch, m, n + 2u, v.z, v.w); }
    if (n + 3u < d.y) { store_c(batch, m, n + 3u, v.w, v.z); }
}
