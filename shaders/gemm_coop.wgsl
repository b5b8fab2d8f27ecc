// Cooperative-matrix GEMM core: the interface of gemm.wgsl (dims, load_a, load_b,
// store_c, begin_rows, B_ALONG_K; load_a4, load_b4 under VEC_A, VEC_B), whose
// checked_a / checked_b it uses, so matmul, conv2d and conv_transpose run on it unchanged.
// Needs `enable wgpu_cooperative_matrix;`.
// Defines (chosen at plan time from the adapter, never assumed):
//   CS: u32   edge of the square coop tile (8 or 16)
//   SG: u32   the adapter's fixed subgroup size; a workgroup is 4 subgroups, 4 SG invocations
//   CA, CB, CC: coop_mat{CS}x{CS}<f16, A>, <f16, B>, <f32, C>
//
// A workgroup computes a 64x64 block of C. Subgroup s owns the 32x32 quadrant
// (s / 2, s % 2) as (32 / CS)^2 f32 accumulator tiles. K advances BK = 32 at a time: the
// whole workgroup stages A [64][BK] and B [BK][64] as f16 in workgroup memory, rows padded
// by 8 halves against bank conflicts (every row start and tile offset stays 16-byte
// aligned), out-of-range elements as 0, so any M, N, K works and nothing is read out of
// bounds. The epilogue goes through workgroup memory: a subgroup stores one accumulator
// tile row-major into its own CS x CS f32 staging area and its invocations add the bias
// and hand each in-range element to store_c (activation, residual, output type), and every
// element to keep_c; end_block follows the block's last store.
// Explicit workgroupBarrier() at every hand-off: with the feature on, wgpu enables the
// Vulkan memory model but naga emits no memory semantics (gfx-rs/wgpu#8805).
// Grid: (ceil(N / 64), ceil(M / 64), batch).

const CB_M: u32 = 64u;
const CB_N: u32 = 64u;
const CB_K: u32 = 32u;
const PAD: u32 = 8u;
const A_STRIDE: u32 = CB_K + PAD;      // halves per staged A row
const B_STRIDE: u32 = CB_N + PAD;      // halves per staged B row
const QUAD: u32 = 32u;                 // a subgroup's quadrant edge
const AT: u32 = QUAD / CS;             // accumulator tiles per quadrant edge
const WG: u32 = 4u * SG;

var<workgroup> coop_a: array<f16, CB_M * A_STRIDE>;        // [m][k], row-major
var<workgroup> coop_b: array<f16, CB_K * B_STRIDE>;        // [k][n], row-major
var<workgroup> coop_stage: array<f32, 4u * CS * CS>;       // [subgroup][CS][CS]

@compute @workgroup_size(WG)
fn gemm_coop(
    @builtin(local_invocation_index) t: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_id) sg: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let d = dims();
    let batch = wid.z;
    let m0 = wid.y * CB_M;
    let n0 = wid.x * CB_N;
    block_n0 = n0;
    let qm = (sg / 2u) * QUAD;
    let qn = (sg % 2u) * QUAD;
    begin_rows(batch, m0, CB_M, t, WG);
    workgroupBarrier();
    var acc: array<CC, AT * AT>;                            // [i][j] = acc[i * AT + j]
    for (var i = 0u; i < AT * AT; i++) {
        acc[i] = CC();
    }
    for (var k0 = 0u; k0 < d.z; k0 += CB_K) {
        // Stage A: neighbouring invocations take neighbouring k (A rows run along k),
        // four at a time where VEC_A.
        if (VEC_A) {
            for (var e = t; e < CB_M * CB_K / 4u; e += WG) {
                let r = e / (CB_K / 4u);
                let c = (e % (CB_K / 4u)) * 4u;
                var v = vec4<f32>();
                if (m0 + r < d.x && k0 + c < d.z) {
                    v = load_a4(batch, m0 + r, k0 + c);
                }
                for (var j = 0u; j < 4u; j++) {
                    coop_a[r * A_STRIDE + c + j] = f16(v[j]);
                }
            }
        } else {
            for (var e = t; e < CB_M * CB_K; e += WG) {
                let r = e / CB_K;
                let c = e % CB_K;
                coop_a[r * A_STRIDE + c] = f16(checked_a(batch, m0 + r, k0 + c, d));
            }
        }
        // Stage B: along k where B is contiguous along k, else along n; four at a time
        // along that dim where VEC_B.
        if (VEC_B) {
            for (var e = t; e < CB_K * CB_N / 4u; e += WG) {
                var r = e / (CB_N / 4u);
                var c = (e % (CB_N / 4u)) * 4u;
                if (B_ALONG_K) {
                    r = (e % (CB_K / 4u)) * 4u;
                    c = e / (CB_K / 4u);
                }
                var v = vec4<f32>();
                if (k0 + r < d.z && n0 + c < d.y) {
                    v = load_b4(batch, k0 + r, n0 + c);
                }
                let step = select(1u, B_STRIDE, B_ALONG_K);
                for (var j = 0u; j < 4u; j++) {
                    coop_b[r * B_STRIDE + c + j * step] = f16(v[j]);
                }
            }
        } else {
            for (var e = t; e < CB_K * CB_N; e += WG) {
                var r = e / CB_N;
                var c = e % CB_N;
                if (B_ALONG_K) {
                    r = e % CB_K;
                    c = e / CB_K;
                }
                coop_b[r * B_STRIDE + c] = f16(checked_b(batch, k0 + r, n0 + c, d));
            }
        }
        workgroupBarrier();
        for (var kk = 0u; kk < CB_K; kk += CS) {
            var a: array<CA, AT>;
            for (var i = 0u; i < AT; i++) {
                a[i] = coopLoadT<CA>(&coop_a[(qm + i * CS) * A_STRIDE + kk], A_STRIDE);
            }
            for (var j = 0u; j < AT; j++) {
                let b = coopLoadT<CB>(&coop_b[kk * B_STRIDE + qn + j * CS], B_STRIDE);
                for (var i = 0u; i < AT; i++) {
                    acc[i * AT + j] = coopMultiplyAdd(a[i], b, acc[i * AT + j]);
                }
            }
        }
        workgroupBarrier();
    }
    let stage = sg * CS * CS;
    for (var i = 0u; i < AT; i++) {
        for (var j = 0u; j < AT; j++) {
            coopStoreT(acc[i * AT + j], &coop_stage[stage], CS);
            workgroupBarrier();
            for (var e = lane; e < CS * CS; e += SG) {
                let r = qm + i * CS + e / CS;
                let c = qn + j * CS + e % CS;
                let m = m0 + r;
                let n = n0 + c;
                // Column n ^ 1 is element e ^ 1 of the staged tile (CS is even).
                let v = with_bias(batch, m, n, coop_stage[stage + e], d);
                let pair = with_bias(batch, m, n ^ 1u, coop_stage[stage + (e ^ 1u)], d);
                if (m < d.x && n < d.y) {
                    store_c(batch, m, n, v, pair);
                }
                keep_c(batch, m, n, v, pair, r * CB_N + c);
            }
            workgroupBarrier();
        }
    }
    end_block(batch, m0, n0, t, WG);
}
