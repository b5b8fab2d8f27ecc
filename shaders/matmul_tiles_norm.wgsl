// matmul with a LayerNorm of each output row after its epilogue, on the tiled core, for
// many rows: a post-norm block's residual branch and its norm as one dispatch, y[m, :] =
// layer_norm(epilogue(A' @ B)[m, :]) with out_gamma, out_beta [N]. A workgroup owns 64
// whole rows: it computes their 64x64 blocks one after another along N (gemm.wgsl's
// tiled_block), each stored through the epilogue into c as TY, then normalises its rows
// in place, one row per invocation, from the values as stored: the statistics in f32
// and in two passes, as the CPU reference takes them of its stored linear output. Any N.
// matmul_rows_norm.wgsl is the kernel for few rows. Follows matmul.wgsl, gemm.wgsl, a
// rows8 part and the no-norm, no-rope and no-stats parts.
// Defines: TW (out_gamma, out_beta). Grid: (ceil(M / 64), 1, batch): the row blocks go
// along x, because with them along y (a grid of width 1) both lavapipes ran the kernel
// about ten times as slowly (5376 x 256 x 256: 0.96 s against 0.09 s on Mesa 26).

@group(0) @binding(11) var<storage, read> out_gamma: array<TW>;  // [N]
@group(0) @binding(12) var<storage, read> out_beta: array<TW>;   // [N]

@compute @workgroup_size(8, 8)
fn matmul_tiles_norm(@builtin(local_invocation_id) lid: vec3<u32>,
                     @builtin(workgroup_id) wid: vec3<u32>) {
    let d = dims();
    let batch = wid.z;
    let m0 = wid.x * TILE_M;
    let t = lid.y * 8u + lid.x;
    begin_rows(batch, m0, TILE_M, t, 64u);
    workgroupBarrier();
    for (var n0 = 0u; n0 < d.y; n0 += TILE_N) {
        tiled_block(batch, m0, n0, lid);
    }
    // Every block's stores are visible to the whole workgroup after this.
    storageBarrier();
    let m = m0 + t;
    if (m >= d.x) {
        return;
    }
    let row = batch * p.c_bs + m * p.n;
    let inv_n = 1.0 / f32(d.y);
    var s = 0.0;
    for (var n = 0u; n < d.y; n++) {
        s += f32(c[row + n]);
    }
    let mean = s * inv_n;
    var q = 0.0;
    for (var n = 0u; n < d.y; n++) {
        let e = f32(c[row + n]) - mean;
        q += e * e;
    }
    let inv = inverseSqrt(q * inv_n + p.ln_eps);
    for (var n = 0u; n < d.y; n++) {
        let v = (f32(c[row + n]) - mean) * inv;
        c[row + n] = TY(v * f32(out_gamma[n]) + f32(out_beta[n]));
    }
}
