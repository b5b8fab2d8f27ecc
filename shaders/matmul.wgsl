// Matmul on the GEMM core: C = act(A' @ B + bias) + R, f32 accumulation. A' is A as the
// core reads it, in f32: with HAS_ADD, A + A2 (a position embedding) for the batches below
// add_below (the planes of a stacked Linear that read it) and the columns of C from
// add_from on (Linears concatenated along N, the later ones reading it); with GATED,
// silu(A) * A2 (SwiGLU's product); then `normed` from the part that follows this file.
// After the bias (which the GEMM core adds), `rotated` from the part after that. Parts:
//   matmul_norm.wgsl (each row of A' LayerNorm-ed as it is read) or matmul_no_norm.wgsl;
//   matmul_rope.wgsl (EVA02's RoPE of q and k) or matmul_no_rope.wgsl;
//   and, for a LayerNorm of each output row, matmul_rows_norm.wgsl's own kernel.
// Defines: TRANS_B, HAS_BIAS, HAS_RES, HAS_ADD, GATED, VEC_A, VEC_B, Y_HALF (TY is f16):
// bool; ACT: u32 (ACT_*); TA, TB, TY, TA2. a4 and b4 are a and b again, read four at a time (gemm.wgsl).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    a_bs: u32,  // batch stride of A in elements
    b_bs: u32,  // batch stride of B (0: one B for every batch)
    c_bs: u32,  // batch stride of C and R
    bias_bs: u32,  // batch stride of the bias (0: one bias for every batch)
    add_below: u32,  // batches that read A + A2 (HAS_ADD)
    rope_below: u32,  // batches rotated (matmul_rope.wgsl)
    rope_start: u32,  // first row rotated
    rope_count: u32,  // rows rotated
    head_dim: u32,
    ln_eps: f32,  // the row norm's epsilon (matmul_norm.wgsl)
    add_from: u32,  // the first column whose blocks read A + A2 (HAS_ADD; a multiple of 64)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<TA>;        // [batch, M, K]
@group(0) @binding(2) var<storage, read> b: array<TB>;        // [batch?, K, N], or [batch?, N, K] if TRANS_B
@group(0) @binding(3) var<storage, read> bias: array<TB>;     // [batch?, N]
@group(0) @binding(4) var<storage, read> res: array<TY>;      // [batch, M, N]
@group(0) @binding(5) var<storage, read_write> c: array<TY>;  // [batch, M, N]
@group(0) @binding(6) var<storage, read> a2: array<TA2>;      // a's shape (HAS_ADD, GATED)
@group(0) @binding(7) var<storage, read> a4: array<vec4<TA>>; // a (VEC_A)
@group(0) @binding(8) var<storage, read> b4: array<vec4<TB>>; // b (VEC_B)

const B_ALONG_K: bool = TRANS_B;

fn dims() -> vec3<u32> {
    return vec3<u32>(p.m, p.n, p.k);
}

// Whether this batch's A is read with A2 added for the block of C being computed.
fn adds(batch: u32) -> bool {
    return HAS_ADD && batch < p.add_below && block_n0 >= p.add_from;
}

// A[m, k] before the row norm.
fn raw_a(batch: u32, m: u32, k: u32) -> f32 {
    let i = batch * p.a_bs + m * p.k + k;
    let v = f32(a[i]);
    if (adds(batch)) {
        return v + f32(a2[i]);
    }
    if (GATED) {
        return silu(v) * f32(a2[i]);
    }
    return v;
}

// A[m, k..k + 4] before the row norm: a row of A starts at a multiple of 4 where VEC_A.
fn raw_a4(batch: u32, m: u32, k: u32) -> vec4<f32> {
    let i = batch * p.a_bs + m * p.k + k;
    let v = vec4<f32>(a4[i / 4u]);
    if (GATED) {
        return vec4<f32>(silu(v.x), silu(v.y), silu(v.z), silu(v.w)) * a2_4(i);
    }
    if (adds(batch)) {
        return v + a2_4(i);
    }
    return v;
}

fn a2_4(i: u32) -> vec4<f32> {
    return vec4<f32>(f32(a2[i]), f32(a2[i + 1u]), f32(a2[i + 2u]), f32(a2[i + 3u]));
}

fn load_a(batch: u32, m: u32, k: u32) -> f32 {
    return normed(m, k, raw_a(batch, m, k));
}

fn load_a4(batch: u32, m: u32, k: u32) -> vec4<f32> {
    return normed4(m, k, raw_a4(batch, m, k));
}

fn load_b4(batch: u32, k: u32, n: u32) -> vec4<f32> {
    if (TRANS_B) {
        return vec4<f32>(b4[(batch * p.b_bs + n * p.k + k) / 4u]);
    }
    return vec4<f32>(b4[(batch * p.b_bs + k * p.n + n) / 4u]);
}

fn load_b(batch: u32, k: u32, n: u32) -> f32 {
    if (TRANS_B) {
        return f32(b[batch * p.b_bs + n * p.k + k]);
    }
    return f32(b[batch * p.b_bs + k * p.n + n]);
}

// The bias is per column, added by the GEMM core (gemm.wgsl).
const BIAS_ROWS: bool = false;
const BIAS_COLS: bool = HAS_BIAS;

fn bias_of(batch: u32, n: u32) -> f32 {
    return f32(bias[batch * p.bias_bs + n]);
}

// Output (m, n) from its accumulator with the bias (and `pair`, RoPE's partner, with its
// own): rotation, activation, residual.
fn epilogue(batch: u32, m: u32, n: u32, acc: f32, pair: f32) -> f32 {
    var v = rotated(batch, m, n, acc, pair);
    v = activate(v, ACT);
    if (HAS_RES) {
        v += f32(res[batch * p.c_bs + m * p.n + n]);
    }
    return v;
}

fn store_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32) {
    c[batch * p.c_bs + m * p.n + n] = TY(epilogue(batch, m, n, acc, pair));
}
