// Matmul on the GEMM core: C = act(A @ B + bias) + R, f32 accumulation.
// Defines: TRANS_B, HAS_BIAS, HAS_RES: bool; ACT: u32 (ACT_*); TA, TB, TY: element types.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    a_bs: u32,  // batch stride of A in elements
    b_bs: u32,  // batch stride of B (0: one B for every batch)
    c_bs: u32,  // batch stride of C and R
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<TA>;        // [batch, M, K]
@group(0) @binding(2) var<storage, read> b: array<TB>;        // [batch?, K, N], or [batch?, N, K] if TRANS_B
@group(0) @binding(3) var<storage, read> bias: array<TB>;     // [N]
@group(0) @binding(4) var<storage, read> res: array<TY>;      // [batch, M, N]
@group(0) @binding(5) var<storage, read_write> c: array<TY>;  // [batch, M, N]

const B_ALONG_K: bool = TRANS_B;

fn dims() -> vec3<u32> {
    return vec3<u32>(p.m, p.n, p.k);
}

fn load_a(batch: u32, m: u32, k: u32) -> f32 {
    return f32(a[batch * p.a_bs + m * p.k + k]);
}

fn load_b(batch: u32, k: u32, n: u32) -> f32 {
    if (TRANS_B) {
        return f32(b[batch * p.b_bs + n * p.k + k]);
    }
    return f32(b[batch * p.b_bs + k * p.n + n]);
}

fn store_c(batch: u32, m: u32, n: u32, acc: f32) {
    let i = batch * p.c_bs + m * p.n + n;
    var v = acc;
    if (HAS_BIAS) {
        v += f32(bias[n]);
    }
    v = activate(v, ACT);
    if (HAS_RES) {
        v += f32(res[i]);
    }
    c[i] = TY(v);
}
