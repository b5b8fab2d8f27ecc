// A self-attention block on few rows in one dispatch (ops/attn_rows.rs), with the Linear
// layer before it and the FFN after it where a post-norm decoder has them:
//   u = x, or LayerNorm_pre(x Wp^T + bp + pre_res) where HAS_PRE (rounded to TY);
//   h = LayerNorm_in(u) where NORM_IN (f32, not rounded), else u;
//   q = (h + pos) Wq^T + bq, k = (h + pos) Wk^T + bk, v = h Wv^T + bv (pos where HAS_POS,
//     added in f32), each rounded to TI as the GEMM that writes them would;
//   o = softmax(scale q_h . k_h) v_h for each head h of HD columns, rounded to TI;
//   z = u + o Wo^T + bo, LayerNorm_out-ed where NORM_OUT (rounded to TY);
//   y = z, or LayerNorm_ffn(z + act(z W1^T + b1) W2^T + b2) where HAS_FFN (the hidden
//     layer rounded to TY).
// Norms are from f32 sums in two passes (wg_rows.wgsl), as the CPU reference. One
// workgroup of 256 holds all RN rows (the queries attend to each other) in workgroup
// memory: X (the block's input, normalised, then o), XP (h + pos, then sums before
// their norms), QKV, U (u, then z: the residuals), S (scores) and FH (the FFN's hidden
// rows). Invocation t computes columns t, t + 256, ... of a layer over all of K, one
// load of each weight for every row. Follows reduce.wgsl and wg_rows.wgsl.
// Defines: TX (x), TP (pos), TI (q, k, v, o), TY (u, z, y, pre_res), TW (weights, biases,
// norm weights); RN (M), W (width), HEADS, FW (the FFN's width, 1 without one), FFN_ACT
// (ACT_*): u32; HAS_PRE, PRE_BIAS, HAS_POS, QKV_BIAS, OUT_BIAS, NORM_IN, NORM_OUT,
// HAS_FFN, I_HALF, Y_HALF (TI, TY are f16): bool. Grid: (1, 1, 1).

struct Params {
    eps_pre: f32,
    eps_in: f32,
    eps_out: f32,
    eps_ffn: f32,
    scale: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<TX>;          // [RN, W]
@group(0) @binding(2) var<storage, read> pos: array<TP>;        // [RN, W]
@group(0) @binding(3) var<storage, read> wqkv: array<TW>;       // [3 W, W]: q, k, v
@group(0) @binding(4) var<storage, read> bqkv: array<TW>;       // [3 W]
@group(0) @binding(5) var<storage, read> wo: array<TW>;         // [W, W]
@group(0) @binding(6) var<storage, read> bo: array<TW>;         // [W]
@group(0) @binding(7) var<storage, read_write> y: array<TY>;    // [RN, W]
@group(0) @binding(8) var<storage, read> in_gamma: array<TW>;   // [W] each
@group(0) @binding(9) var<storage, read> in_beta: array<TW>;
@group(0) @binding(10) var<storage, read> out_gamma: array<TW>;
@group(0) @binding(11) var<storage, read> out_beta: array<TW>;
@group(0) @binding(12) var<storage, read> pre_w: array<TW>;     // [W, W]
@group(0) @binding(13) var<storage, read> pre_b: array<TW>;     // [W]
@group(0) @binding(14) var<storage, read> pre_res: array<TY>;   // [RN, W]
@group(0) @binding(15) var<storage, read> pre_gamma: array<TW>;
@group(0) @binding(16) var<storage, read> pre_beta: array<TW>;
@group(0) @binding(17) var<storage, read> fc1_w: array<TW>;     // [FW, W]
@group(0) @binding(18) var<storage, read> fc1_b: array<TW>;     // [FW]
@group(0) @binding(19) var<storage, read> fc2_w: array<TW>;     // [W, FW]
@group(0) @binding(20) var<storage, read> fc2_b: array<TW>;     // [W]
@group(0) @binding(21) var<storage, read> ffn_gamma: array<TW>;
@group(0) @binding(22) var<storage, read> ffn_beta: array<TW>;

const HD: u32 = W / HEADS;
const X: u32 = 0u;                  // [RN][W]
const XP: u32 = RN * W;             // [RN][W]
const QKV: u32 = 2u * RN * W;       // [RN][3 W]
const U: u32 = 5u * RN * W;         // [RN][W]
const S: u32 = 6u * RN * W;         // [HEADS][RN (query)][RN (key)]
const FH: u32 = S + HEADS * RN * RN; // [RN][FW]
var<workgroup> h: array<f32, FH + RN * FW>;

// The layers and norms by number.
const PRE: u32 = 0u;
const IN: u32 = 1u;
const QKV_L: u32 = 1u;
const OUT: u32 = 2u;
const FC1: u32 = 3u;
const FC2: u32 = 4u;
const FFN: u32 = 3u;

fn weight(l: u32, i: u32) -> f32 {
    switch l {
        case 0u: { return f32(pre_w[i]); }
        case 1u: { return f32(wqkv[i]); }
        case 2u: { return f32(wo[i]); }
        case 3u: { return f32(fc1_w[i]); }
        default: { return f32(fc2_w[i]); }
    }
}

fn bias(l: u32, c: u32) -> f32 {
    switch l {
        case 0u: { return select(0.0, f32(pre_b[c]), PRE_BIAS); }
        case 1u: { return select(0.0, f32(bqkv[c]), QKV_BIAS); }
        case 2u: { return select(0.0, f32(bo[c]), OUT_BIAS); }
        case 3u: { return f32(fc1_b[c]); }
        default: { return f32(fc2_b[c]); }
    }
}

// Layer l's output v (the product plus the bias) at row r, column c, where it goes.
fn store(l: u32, r: u32, c: u32, v: f32) {
    switch l {
        case 0u: { h[XP + r * W + c] = v + f32(pre_res[r * W + c]); }
        case 1u: { h[QKV + r * 3u * W + c] = as_stored(v, I_HALF); }
        case 3u: { h[FH + r * FW + c] = as_stored(activate(v, FFN_ACT), Y_HALF); }
        default: { h[XP + r * W + c] = v + h[U + r * W + c]; }  // OUT, FC2
    }
}

// Layer l ([n, k] weights) on the rows at `src` (row stride k): q's and k's columns read
// XP instead where HAS_POS.
fn layer(l: u32, src: u32, k: u32, n: u32, t: u32) {
    for (var c = t; c < n; c += 256u) {
        let at = select(src, XP, l == QKV_L && HAS_POS && c < 2u * W);
        var acc: array<f32, RN>;
        for (var i = 0u; i < k; i++) {
            let wv = weight(l, c * k + i);
            for (var r = 0u; r < RN; r++) {
                acc[r] = fma(h[at + r * k + i], wv, acc[r]);
            }
        }
        let b = bias(l, c);
        for (var r = 0u; r < RN; r++) {
            store(l, r, c, acc[r] + b);
        }
    }
    workgroupBarrier();
}

// LayerNorm `which` (PRE, IN, OUT, FFN) of every row of the block at `at` in place.
fn norm_rows(at: u32, which: u32, t: u32) {
    var eps: f32;
    switch which {
        case 0u: { eps = p.eps_pre; }
        case 1u: { eps = p.eps_in; }
        case 2u: { eps = p.eps_out; }
        default: { eps = p.eps_ffn; }
    }
    for (var r = 0u; r < RN; r++) {
        let row = at + r * W;
        let mv = wg_row_moments(row, W, t);
        let inv = inverseSqrt(mv.y + eps);
        for (var i = t; i < W; i += 256u) {
            var g: f32;
            var b: f32;
            switch which {
                case 0u: { g = f32(pre_gamma[i]); b = f32(pre_beta[i]); }
                case 1u: { g = f32(in_gamma[i]); b = f32(in_beta[i]); }
                case 2u: { g = f32(out_gamma[i]); b = f32(out_beta[i]); }
                default: { g = f32(ffn_gamma[i]); b = f32(ffn_beta[i]); }
            }
            h[row + i] = (h[row + i] - mv.x) * inv * g + b;
        }
    }
    workgroupBarrier();
}

// U = the rows at XP as a layer writes them (rounded to TY).
fn keep_rounded(t: u32) {
    for (var i = t; i < RN * W; i += 256u) {
        h[U + i] = as_stored(h[XP + i], Y_HALF);
    }
    workgroupBarrier();
}

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) t: u32) {
    // u into U, and the block's input into X.
    if (HAS_PRE) {
        for (var i = t; i < RN * W; i += 256u) {
            h[X + i] = f32(x[i]);
        }
        workgroupBarrier();
        layer(PRE, X, W, W, t);
        norm_rows(XP, PRE, t);
        keep_rounded(t);
    } else {
        for (var i = t; i < RN * W; i += 256u) {
            h[U + i] = f32(x[i]);
        }
        workgroupBarrier();
    }
    for (var i = t; i < RN * W; i += 256u) {
        h[X + i] = h[U + i];
    }
    workgroupBarrier();
    if (NORM_IN) {
        norm_rows(X, IN, t);
    }
    if (HAS_POS) {
        for (var i = t; i < RN * W; i += 256u) {
            h[XP + i] = h[X + i] + f32(pos[i]);
        }
        workgroupBarrier();
    }
    layer(QKV_L, X, W, 3u * W, t);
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
        h[X + e] = as_stored(o, I_HALF);
    }
    workgroupBarrier();
    // z = u + o Wo^T + bo into XP, normalised where NORM_OUT.
    layer(OUT, X, W, W, t);
    if (NORM_OUT) {
        norm_rows(XP, OUT, t);
    }
    if (HAS_FFN) {
        // z as stored is the FFN's input and residual.
        keep_rounded(t);
        layer(FC1, U, W, FW, t);
        layer(FC2, FH, FW, W, t);
        norm_rows(XP, FFN, t);
    }
    for (var i = t; i < RN * W; i += 256u) {
        y[i] = TY(h[XP + i]);
    }
}
