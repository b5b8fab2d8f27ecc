// attn_coop: flash attention on cooperative matrices, after attention.wgsl (its bindings,
// Params, hidden() and row_uses_mask()). Needs `enable wgpu_cooperative_matrix;` and
// HEAD_DIM a multiple of CS; q, k, v of any type are staged as f16.
// Defines: CS (coop tile edge), SG (fixed subgroup size), CA, CB, CC (as gemm_coop.wgsl).
//
// One workgroup = one subgroup, for CS queries of one head. Keys and values stream
// through workgroup memory in blocks of KB keys (f16, rows padded by 8 halves):
//   S [CS, KB] = (Q * scale) K^T           coopMultiplyAdd over HEAD_DIM / CS steps
//   online softmax per query row, in f32   (S through workgroup memory; masked keys
//                                           and keys past nk get weight 0)
//   O [CS, HEAD_DIM] = O * alpha + P V     P as f16 in workgroup memory, P V by coop
//                                           tiles, O kept in f32 workgroup memory
// No Nq x Nk matrix exists anywhere. A row whose keys are all hidden attends to every key
// (Mask2Former's rule), as in the other kernels. Explicit barriers at every hand-off
// (gfx-rs/wgpu#8805). Grid: (ceil(nq / CS), heads, 1).

const KB: u32 = 32u;                       // keys per block
const FA_PAD: u32 = 8u;
const D_STRIDE: u32 = HEAD_DIM + FA_PAD;   // halves per staged q / k / v row
const P_STRIDE: u32 = KB + FA_PAD;         // halves per staged P row

var<workgroup> fa_q: array<f16, CS * D_STRIDE>;        // [query][d], pre-scaled
var<workgroup> fa_k: array<f16, KB * D_STRIDE>;        // [key][d]
var<workgroup> fa_v: array<f16, KB * D_STRIDE>;        // [key][d]
var<workgroup> fa_s: array<f32, CS * KB>;              // [query][key] scores
var<workgroup> fa_p: array<f16, CS * P_STRIDE>;        // [query][key] weights
var<workgroup> fa_o: array<f32, CS * HEAD_DIM>;        // [query][d] running output
var<workgroup> fa_pv: array<f32, CS * CS>;             // one P V tile
var<workgroup> fa_alpha: array<f32, CS>;               // per-row rescale of O this block

@compute @workgroup_size(SG)
fn attn_coop(@builtin(local_invocation_index) lane: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let q0 = wid.x * CS;
    let h = wid.y;
    let width = p.heads * HEAD_DIM;
    // Stage Q (scaled; rows past nq as 0) and clear O.
    for (var e = lane; e < CS * HEAD_DIM; e += SG) {
        let r = e / HEAD_DIM;
        let d = e % HEAD_DIM;
        var x = 0.0;
        if (q0 + r < p.nq) {
            x = f32(q[(q0 + r) * width + h * HEAD_DIM + d]) * p.scale;
        }
        fa_q[r * D_STRIDE + d] = f16(x);
        fa_o[e] = 0.0;
    }
    // Per-row softmax state; lane r < CS owns row r (lanes may own several rows).
    var m: array<f32, 2>;
    var l: array<f32, 2>;
    var masked: array<bool, 2>;
    for (var t = 0u; t < 2u; t++) {
        m[t] = -3.4e38;
        l[t] = 0.0;
        let r = lane + t * SG;
        masked[t] = r < CS && q0 + r < p.nq && row_uses_mask(q0 + r);
    }
    workgroupBarrier();
    for (var j0 = 0u; j0 < p.nk; j0 += KB) {
        for (var e = lane; e < KB * HEAD_DIM; e += SG) {
            let j = j0 + e / HEAD_DIM;
            let d = e % HEAD_DIM;
            var kx = 0.0;
            var vx = 0.0;
            if (j < p.nk) {
                let src = j * width + h * HEAD_DIM + d;
                kx = f32(k[src]);
                vx = f32(v[src]);
            }
            fa_k[(e / HEAD_DIM) * D_STRIDE + d] = f16(kx);
            fa_v[(e / HEAD_DIM) * D_STRIDE + d] = f16(vx);
        }
        workgroupBarrier();
        // S = Q K^T, one CS x CS tile per CS keys; K^T is K read column-major.
        for (var jt = 0u; jt < KB; jt += CS) {
            var s = CC();
            for (var d0 = 0u; d0 < HEAD_DIM; d0 += CS) {
                let a = coopLoadT<CA>(&fa_q[d0], D_STRIDE);
                let b = coopLoad<CB>(&fa_k[jt * D_STRIDE + d0], D_STRIDE);
                s = coopMultiplyAdd(a, b, s);
            }
            coopStoreT(s, &fa_s[jt], KB);
        }
        workgroupBarrier();
        // Online softmax: new row maxima, weights P (f16), and O's rescale factors.
        for (var t = 0u; t < 2u; t++) {
            let r = lane + t * SG;
            if (r >= CS) {
                continue;
            }
            var m_new = m[t];
            for (var jj = 0u; jj < KB; jj++) {
                let j = j0 + jj;
                if (j < p.nk && !(masked[t] && hidden(q0 + r, j))) {
                    m_new = max(m_new, fa_s[r * KB + jj]);
                }
            }
            let alpha = exp(m[t] - m_new);
            var sum = 0.0;
            for (var jj = 0u; jj < KB; jj++) {
                let j = j0 + jj;
                var w = 0.0;
                if (j < p.nk && !(masked[t] && hidden(q0 + r, j))) {
                    w = exp(fa_s[r * KB + jj] - m_new);
                }
                fa_p[r * P_STRIDE + jj] = f16(w);
                sum += w;
            }
            l[t] = l[t] * alpha + sum;
            m[t] = m_new;
            fa_alpha[r] = alpha;
        }
        workgroupBarrier();
        // O = O * alpha + P V, one CS-wide column tile of O at a time.
        for (var dt = 0u; dt < HEAD_DIM; dt += CS) {
            var pv = CC();
            for (var kk = 0u; kk < KB; kk += CS) {
                let a = coopLoadT<CA>(&fa_p[kk], P_STRIDE);
                let b = coopLoadT<CB>(&fa_v[kk * D_STRIDE + dt], D_STRIDE);
                pv = coopMultiplyAdd(a, b, pv);
            }
            coopStoreT(pv, &fa_pv[0], CS);
            workgroupBarrier();
            for (var e = lane; e < CS * CS; e += SG) {
                let r = e / CS;
                let o_i = r * HEAD_DIM + dt + e % CS;
                fa_o[o_i] = fa_o[o_i] * fa_alpha[r] + fa_pv[e];
            }
            workgroupBarrier();
        }
    }
    // Normalise and write; each lane divides the rows it owns by their sums.
    for (var t = 0u; t < 2u; t++) {
        let r = lane + t * SG;
        if (r < CS) {
            fa_alpha[r] = 1.0 / l[t];
        }
    }
    workgroupBarrier();
    for (var e = lane; e < CS * HEAD_DIM; e += SG) {
        let r = e / HEAD_DIM;
        if (q0 + r < p.nq) {
            o[(q0 + r) * width + h * HEAD_DIM + e % HEAD_DIM] = TQ(fa_o[e] * fa_alpha[r]);
        }
    }
    if (HAS_STATS) {
        // Each lane the rows it owns, from the values as stored.
        for (var t = 0u; t < 2u; t++) {
            let r = lane + t * SG;
            if (r < CS && q0 + r < p.nq) {
                var sum = 0.0;
                for (var d = 0u; d < HEAD_DIM; d++) {
                    sum += stored_q(fa_o[r * HEAD_DIM + d] * fa_alpha[r]);
                }
                let mean = sum / f32(HEAD_DIM);
                var m2 = 0.0;
                for (var d = 0u; d < HEAD_DIM; d++) {
                    let e = stored_q(fa_o[r * HEAD_DIM + d] * fa_alpha[r]) - mean;
                    m2 += e * e;
                }
                put_stats(q0 + r, h, vec2<f32>(mean, m2));
            }
        }
    }
}
