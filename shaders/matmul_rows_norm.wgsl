// matmul with a LayerNorm of each output row in its epilogue, a post-norm block's residual
// branch and its norm as one dispatch: y[m, :] = layer_norm(epilogue(A' @ B)[m, :]) with
// out_gamma, out_beta [N], the statistics in f32 and in two passes as the CPU reference.
// A workgroup of 256 computes whole rows, RN_ROWS of them (wid.y) by every column: each
// invocation takes columns t, t + 256, ... over all of K, one load of B per k for every
// row, and stages its outputs in workgroup memory, which reduce.wgsl's wg_sum then reduces
// per row. Meant for few rows (the mask decoder's two queries), where the GEMM cores' tiles
// are mostly padding anyway. N <= RN_COLS. Follows matmul.wgsl, gemm.wgsl, reduce.wgsl and
// the no-norm and no-rope parts.
// Defines: TW (out_gamma, out_beta). Grid: (1, ceil(M / RN_ROWS), batch).

@group(0) @binding(11) var<storage, read> out_gamma: array<TW>;  // [N]
@group(0) @binding(12) var<storage, read> out_beta: array<TW>;   // [N]

const RN_ROWS: u32 = 8u;
const RN_COLS: u32 = 512u;

var<workgroup> rn_out: array<f32, RN_ROWS * RN_COLS>;  // [row][column], before the norm

@compute @workgroup_size(256)
fn matmul_rows_norm(@builtin(workgroup_id) wid: vec3<u32>,
                    @builtin(local_invocation_index) t: u32) {
    let d = dims();
    let batch = wid.z;
    let m0 = wid.y * RN_ROWS;
    let rows = min(RN_ROWS, d.x - m0);
    for (var n = t; n < d.y; n += 256u) {
        var acc: array<f32, RN_ROWS>;
        for (var k = 0u; k < d.z; k++) {
            let bv = load_b(batch, k, n);
            for (var r = 0u; r < rows; r++) {
                acc[r] = fma(load_a(batch, m0 + r, k), bv, acc[r]);
            }
        }
        for (var r = 0u; r < rows; r++) {
            let v = with_bias(batch, m0 + r, n, acc[r], d);
            rn_out[r * RN_COLS + n] = epilogue(batch, m0 + r, n, v, 0.0);
        }
    }
    workgroupBarrier();
    let inv_n = 1.0 / f32(d.y);
    for (var r = 0u; r < rows; r++) {
        let row = r * RN_COLS;
        var s = 0.0;
        for (var n = t; n < d.y; n += 256u) {
            s += rn_out[row + n];
        }
        let mean = wg_sum(s, t) * inv_n;
        var q = 0.0;
        for (var n = t; n < d.y; n += 256u) {
            let e = rn_out[row + n] - mean;
            q += e * e;
        }
        let inv = inverseSqrt(wg_sum(q, t) * inv_n + p.ln_eps);
        let out = batch * p.c_bs + (m0 + r) * p.n;
        for (var n = t; n < d.y; n += 256u) {
            let v = (rn_out[row + n] - mean) * inv;
            c[out + n] = TY(v * f32(out_gamma[n]) + f32(out_beta[n]));
        }
    }
}
