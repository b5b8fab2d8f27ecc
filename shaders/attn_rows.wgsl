// A self-attention block on few rows in one dispatch (ops/attn_rows.rs):
//   h = LayerNorm(x) where NORM_IN (in_gamma, in_beta; f32, not rounded), else x;
//   q = (h + pos) Wq^T + bq, k = (h + pos) Wk^T + bk, v = h Wv^T + bv (pos where HAS_POS,
//     added in f32), each rounded to TI as the GEMM that writes them would;
//   o = softmax(scale q_h . k_h) v_h for each head h of HD columns, rounded to TI;
//   y = o Wo^T + bo + res, LayerNorm-ed from f32 where NORM_OUT (out_gamma, out_beta).
// One workgroup of 256 holds all RN rows (the queries attend to each other) in workgroup
// memory: X (the input, then o), XP (the input plus pos, then y before its norm), QKV
// and the scores. Invocation t computes columns t, t + 256, ... of a layer over all of
// K, one load of each weight for every row. Follows reduce.wgsl and wg_rows.wgsl.
// Defines: TX (x), TP (pos), TI (q, k, v, o), TY (res, y), TW (weights, biases, norm
// weights); RN (M), W (width), HEADS: u32; HAS_POS, QKV_BIAS, OUT_BIAS, NORM_IN,
// NORM_OUT: bool. Grid: (1, 1, 1).

struct Params {
    eps_in: f32,
    eps_out: f32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<TX>;          // [RN, W]
@group(0) @binding(2) var<storage, read> pos: array<TP>;        // [RN, W]
@group(0) @binding(3) var<storage, read> wqkv: array<TW>;       // [3 W, W]: q, k, v
@group(0) @binding(4) var<storage, read> bqkv: array<TW>;       // [3 W]
@group(0) @binding(5) var<storage, read> wo: array<TW>;         // [W, W]
@group(0) @binding(6) var<storage, read> bo: array<TW>;         // [W]
@group(0) @binding(7) var<storage, read> res: array<TY>;        // [RN, W]
@group(0) @binding(8) var<storage, read_write> y: array<TY>;    // [RN, W]
@group(0) @binding(9) var<storage, read> in_gamma: array<TW>;   // [W]
@group(0) @binding(10) var<storage, read> in_beta: array<TW>;
@group(0) @binding(11) var<storage, read> out_gamma: array<TW>;
@group(0) @binding(12) var<storage, read> out_beta: array<TW>;

const HD: u32 = W / HEADS;
const X: u32 = 0u;                  // [RN][W]
const XP: u32 = RN * W;             // [RN][W]
const QKV: u32 = 2u * RN * W;       // [RN][3 W]
const S: u32 = 5u * RN * W;         // [HEADS][RN (query)][RN (key)]
var<workgroup> h: array<f32, 5u * RN * W + HEADS * RN * RN>;

// LayerNorm of every row of the block at `at` in place, with weights `which` (0: in).
fn norm_rows(at: u32, which: u32, t: u32) {
    for (var r = 0u; r < RN; r++) {
        let row = at + r * W;
        let mv = wg_row_moments(row, W, t);
        let inv = inverseSqrt(mv.y + select(p.eps_out, p.eps_in, which == 0u));
        for (var i = t; i < W; i += 256u) {
            var g: f32;
            var b: f32;
            if (which == 0u) {
                g = f32(in_gamma[i]);
                b = f32(in_beta[i]);
            } else {
                g = f32(out_gamma[i]);
                b = f32(out_beta[i]);
            }
            h[row + i] = (h[row + i] - mv.x) * inv * g + b;
        }
    }
    workgroupBarrier();
}

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) t: u32) {
    for (var i = t; i < RN * W; i += 256u) {
        h[X + i] = f32(x[i]);
    }
    workgroupBarrier();
    if (NORM_IN) {
        norm_rows(X, 0u, t);
    }
    if (HAS_POS) {
        for (var i = t; i < RN * W; i += 256u) {
            h[XP + i] = h[X + i] + f32(pos[i]);
        }
        workgroupBarrier();
    }
    // q, k, v: column c of the stacked layers; q's and k's read the input plus pos.
    for (var c = t; c < 3u * W; c += 256u) {
        let src = select(X, XP, HAS_POS && c < 2u * W);
        var acc: array<f32, RN>;
        for (var i = 0u; i < W; i++) {
            let wv = f32(wqkv[c * W + i]);
            for (var r = 0u; r < RN; r++) {
                acc[r] = fma(h[src + r * W + i], wv, acc[r]);
            }
        }
        let b = select(0.0, f32(bqkv[c]), QKV_BIAS);
        for (var r = 0u; r < RN; r++) {
            h[QKV + r * 3u * W + c] = f32(TI(acc[r] + b));
        }
    }
    workgroupBarrier();
    // Scores of each head, query i and key j.
    for (var e = t; e < HEADS * RN * RN; e += 256u) {
        let head = e / (RN * RN);
        let qa = QKV + ((e / RN) % RN) * 3u * W + head * HD;
        let ka = QKV + (e % RN) * 3u * W + W + head * HD;
        var s = 0.0;
        for (var d = 0u; d < HD; d++) {
            s = fma(h[qa + d], h[ka + d], s);
        }
        h[S + e] = s * p.scale;
    }
    workgroupBarrier();
    // Softmax over each query's keys, in f32.
    for (var e = t; e < HEADS * RN; e += 256u) {
        let at = S + e * RN;
        var mx = h[at];
        for (var j = 1u; j < RN; j++) {
            mx = max(mx, h[at + j]);
        }
        var sum = 0.0;
        for (var j = 0u; j < RN; j++) {
            let v = exp(h[at + j] - mx);
            h[at + j] = v;
            sum += v;
        }
        for (var j = 0u; j < RN; j++) {
            h[at + j] /= sum;
        }
    }
    workgroupBarrier();
    // o = p v into X, which nothing reads any more.
    for (var e = t; e < RN * W; e += 256u) {
        let i = e / W;
        let c = e % W;
        let probs = S + ((c / HD) * RN + i) * RN;
        var o = 0.0;
        for (var j = 0u; j < RN; j++) {
            o = fma(h[probs + j], h[QKV + j * 3u * W + 2u * W + c], o);
        }
        h[X + e] = f32(TI(o));
    }
    workgroupBarrier();
    // y = o Wo^T + bo + res, into XP where a norm follows.
    for (var c = t; c < W; c += 256u) {
        var acc: array<f32, RN>;
        for (var i = 0u; i < W; i++) {
            let wv = f32(wo[c * W + i]);
            for (var r = 0u; r < RN; r++) {
                acc[r] = fma(h[X + r * W + i], wv, acc[r]);
            }
        }
        let b = select(0.0, f32(bo[c]), OUT_BIAS);
        for (var r = 0u; r < RN; r++) {
            let v = acc[r] + b + f32(res[r * W + c]);
            if (NORM_OUT) {
                h[XP + r * W + c] = v;
            } else {
                y[r * W + c] = TY(v);
            }
        }
    }
    if (NORM_OUT) {
        workgroupBarrier();
        norm_rows(XP, 1u, t);
        for (var i = t; i < RN * W; i += 256u) {
            y[i] = TY(h[XP + i]);
        }
    }
}
