// A chain of up to three Linear layers on few rows, in one dispatch (ops/mlp_rows.rs):
//   h = x, LayerNorm-ed first where NORM_IN (in_gamma, in_beta, f32, not rounded),
//   h = act_l(h @ W_l^T + b_l) for l < LAYERS, each rounded to TY as a layer's own
//   output would be, the last one plus the residual where HAS_RES,
//   y = h, or LayerNorm(h) where NORM_OUT (out_gamma, out_beta).
// A workgroup of 256 computes RN whole rows (wid.x) through every layer: the rows it
// reads and writes stay in workgroup memory, in two halves of RN x HW f32 it alternates
// between. Invocation t computes columns t, t + 256, ... of each layer over all of K, one
// load of W per k for the workgroup's rows. Norm statistics in f32 and in two passes, as
// the CPU reference (wg_rows.wgsl). Follows reduce.wgsl and wg_rows.wgsl.
// With PRE, the chain's input is h = x + pre_a @ pre_w^T (+ pre_b), x the residual stream:
// the plain GEMM core's arithmetic in its order (gemm.wgsl's gemm_plain: products summed
// one k at a time in f32, then the bias, then the residual), rounded to TY as that GEMM
// stores it, so h is its bits; y holds h until the last layer, which adds it (HAS_RES).
// Defines: TX (x), TY (res, y, the rounding of hidden layers), TW (weights, biases, norm
// weights), TP (pre_a); LAYERS: u32 (1 to 3); BIAS0, BIAS1, BIAS2, NORM_IN, NORM_OUT,
// HAS_RES, PRE, PRE_BIAS, Y_HALF (TY is f16): bool;
// ACT0, ACT1, ACT2: u32 (ACT_*); RN, HW: u32 (HW >= every layer's width, RN x HW fits).
// Grid: (ceil(M / RN), 1, 1).

struct Params {
    m: u32,
    k0: u32,  // x's width
    n0: u32,  // the layers' widths
    n1: u32,
    n2: u32,
    eps: f32,  // both norms' epsilon (only one is ever used)
    kp: u32,  // pre_a's width (PRE)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<TX>;        // [M, k0]
@group(0) @binding(2) var<storage, read> w0: array<TW>;       // [n0, k0]
@group(0) @binding(3) var<storage, read> b0: array<TW>;       // [n0]
@group(0) @binding(4) var<storage, read> w1: array<TW>;       // [n1, n0]
@group(0) @binding(5) var<storage, read> b1: array<TW>;       // [n1]
@group(0) @binding(6) var<storage, read> w2: array<TW>;       // [n2, n1]
@group(0) @binding(7) var<storage, read> b2: array<TW>;       // [n2]
@group(0) @binding(8) var<storage, read> res: array<TY>;      // [M, last width]
@group(0) @binding(9) var<storage, read_write> y: array<TY>;  // [M, last width]
@group(0) @binding(10) var<storage, read> gamma: array<TW>;   // the norm's, [k0] or [last]
@group(0) @binding(11) var<storage, read> beta: array<TW>;
@group(0) @binding(12) var<storage, read> pre_a: array<TP>;   // [M, kp] (PRE)
@group(0) @binding(13) var<storage, read> pre_w: array<TW>;   // [k0, kp]
@group(0) @binding(14) var<storage, read> pre_b: array<TW>;   // [k0] (PRE_BIAS)

// Two halves [half][row][column], at offsets A and B (WGSL passes no workgroup pointers).
var<workgroup> h: array<f32, 2u * RN * HW>;
const A: u32 = 0u;
const B: u32 = RN * HW;

fn weight(l: u32, i: u32) -> f32 {
    switch l {
        case 0u: { return f32(w0[i]); }
        case 1u: { return f32(w1[i]); }
        default: { return f32(w2[i]); }
    }
}

fn bias(l: u32, n: u32) -> f32 {
    switch l {
        case 0u: { return select(0.0, f32(b0[n]), BIAS0); }
        case 1u: { return select(0.0, f32(b1[n]), BIAS1); }
        default: { return select(0.0, f32(b2[n]), BIAS2); }
    }
}

fn act(l: u32) -> u32 {
    switch l {
        case 0u: { return ACT0; }
        case 1u: { return ACT1; }
        default: { return ACT2; }
    }
}

fn width(l: u32) -> u32 {
    switch l {
        case 0u: { return p.n0; }
        case 1u: { return p.n1; }
        default: { return p.n2; }
    }
}

// With PRE, h[m, n] before it is stored.
fn pre_out(m: u32, n: u32) -> f32 {
    var acc = 0.0;
    for (var k = 0u; k < p.kp; k++) {
        acc += f32(pre_a[m * p.kp + k]) * f32(pre_w[n * p.kp + k]);
    }
    if (PRE_BIAS) {
        acc = acc + f32(pre_b[n]);
    }
    return acc + f32(x[m * p.k0 + n]);
}

// The last layer's residual at i: res's, or with PRE h's from y.
fn residual_at(i: u32) -> f32 {
    if (PRE) {
        return f32(y[i]);
    }
    return f32(res[i]);
}

// LayerNorm of the first `rows` rows of the half at `at` (width n) in place.
fn norm_rows(at: u32, rows: u32, n: u32, t: u32) {
    for (var r = 0u; r < RN; r++) {
        // Every invocation runs the reductions for all RN rows (uniform control flow);
        // rows past `rows` hold nothing anyone reads.
        let row = at + r * HW;
        let mv = wg_row_moments(row, n, t);
        let inv = inverseSqrt(mv.y + p.eps);
        if (r < rows) {
            for (var i = t; i < n; i += 256u) {
                h[row + i] = (h[row + i] - mv.x) * inv * f32(gamma[i]) + f32(beta[i]);
            }
        }
    }
    workgroupBarrier();
}

// Layer l from the half at `src` (width k) into the one at `dst` (width width(l)): the
// last layer adds the residual and, without NORM_OUT, writes y itself.
fn layer(l: u32, src: u32, dst: u32, k: u32, m0: u32, rows: u32, t: u32) {
    let n = width(l);
    let last = l + 1u == LAYERS;
    for (var col = t; col < n; col += 256u) {
        var acc: array<f32, RN>;
        for (var i = 0u; i < k; i++) {
            let wv = weight(l, col * k + i);
            for (var r = 0u; r < rows; r++) {
                acc[r] = fma(h[src + r * HW + i], wv, acc[r]);
            }
        }
        for (var r = 0u; r < rows; r++) {
            var v = activate(acc[r] + bias(l, col), act(l));
            if (!last) {
                h[dst + r * HW + col] = as_stored(v, Y_HALF);  // a layer's output, as stored
                continue;
            }
            if (HAS_RES) {
                v += residual_at((m0 + r) * n + col);
            }
            if (NORM_OUT) {
                h[dst + r * HW + col] = v;  // normalised from f32, as matmul's OutNorm
            } else {
                y[(m0 + r) * n + col] = TY(v);
            }
        }
    }
    workgroupBarrier();
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    let m0 = wid.x * RN;
    let rows = min(RN, p.m - m0);
    if (PRE) {
        // h as the GEMM stores it, then read back from memory: f32(TY(v)) in registers is
        // another operation (lavapipe's Mesa 26 rounds it otherwise than a store's
        // conversion).
        for (var r = 0u; r < rows; r++) {
            for (var i = t; i < p.k0; i += 256u) {
                y[(m0 + r) * p.k0 + i] = TY(pre_out(m0 + r, i));
            }
        }
        storageBarrier();
    }
    for (var r = 0u; r < rows; r++) {
        for (var i = t; i < p.k0; i += 256u) {
            let at = (m0 + r) * p.k0 + i;
            if (PRE) {
                h[A + r * HW + i] = f32(y[at]);
            } else {
                h[A + r * HW + i] = f32(x[at]);
            }
        }
    }
    workgroupBarrier();
    if (NORM_IN) {
        norm_rows(A, rows, p.k0, t);
    }
    // Layers alternate between the halves: 0 reads A, 1 reads B, 2 reads A.
    layer(0u, A, B, p.k0, m0, rows, t);
    if (LAYERS > 1u) {
        layer(1u, B, A, p.n0, m0, rows, t);
    }
    if (LAYERS > 2u) {
        layer(2u, A, B, p.n1, m0, rows, t);
    }
    if (NORM_OUT) {
        // The last layer's output is in B after one or three layers, in A after two.
        let at = select(B, A, LAYERS == 2u);
        let n = width(LAYERS - 1u);
        norm_rows(at, rows, n, t);
        for (var r = 0u; r < rows; r++) {
            for (var i = t; i < n; i += 256u) {
                y[(m0 + r) * n + i] = TY(h[at + r * HW + i]);
            }
        }
    }
}
