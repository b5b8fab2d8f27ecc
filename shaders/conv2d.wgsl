// Implicit-GEMM 2-D convolution on the GEMM core, batch 1.
// C[co, p] = sum_k W[co, k] * im2col(x)[k, p], k = (ci, ky, kx), p = (oy, ox).
// Defines: HAS_BIAS, HAS_RES, OUT_TOKENS, VEC_A: bool; ACT: u32; T: x, weight and bias type;
// TY: output and residual type.

struct Params {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    ho: u32,
    wo: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;         // [Cin, H, W]
@group(0) @binding(2) var<storage, read> wt: array<T>;        // [Cout, Cin, kh, kw]
@group(0) @binding(3) var<storage, read> bias: array<T>;      // [Cout]
@group(0) @binding(4) var<storage, read> res: array<TY>;      // the output's layout
@group(0) @binding(5) var<storage, read_write> y: array<TY>;  // [Cout, Ho, Wo], or [Ho*Wo, Cout] if OUT_TOKENS
@group(0) @binding(6) var<storage, read> wt4: array<vec4<T>>; // wt, four at a time (VEC_A)

const B_ALONG_K: bool = false;
const VEC_B: bool = false; // B is im2col(x): four neighbours along n are not contiguous

fn dims() -> vec3<u32> {
    return vec3<u32>(p.cout, p.ho * p.wo, p.cin * p.kh * p.kw);
}

// No prologue (the weights are read as they are) and nothing after the tiles.
fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32) {}
fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {}
fn keep_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32, at: u32) {}
fn end_block(batch: u32, m0: u32, n0: u32, t: u32, wg: u32) {}

fn load_a(batch: u32, m: u32, k: u32) -> f32 {
    return f32(wt[m * p.cin * p.kh * p.kw + k]);
}

// W[m, k..k + 4]: a filter row starts at a multiple of 4 where VEC_A (K % 4 == 0).
fn load_a4(batch: u32, m: u32, k: u32) -> vec4<f32> {
    return vec4<f32>(wt4[(m * p.cin * p.kh * p.kw + k) / 4u]);
}

fn load_b4(batch: u32, k: u32, n: u32) -> vec4<f32> {
    return vec4<f32>(load_b(batch, k, n), load_b(batch, k, n + 1u),
        load_b(batch, k, n + 2u), load_b(batch, k, n + 3u)); // not called: VEC_B is false
}

fn load_b(batch: u32, k: u32, n: u32) -> f32 {
    let taps = p.kh * p.kw;
    let ci = k / taps;
    let ky = (k % taps) / p.kw;
    let kx = k % p.kw;
    let iy = i32((n / p.wo) * p.stride + ky) - i32(p.pad);
    let ix = i32((n % p.wo) * p.stride + kx) - i32(p.pad);
    if (iy < 0 || ix < 0 || iy >= i32(p.h) || ix >= i32(p.w)) {
        return 0.0;
    }
    return f32(x[(ci * p.h + u32(iy)) * p.w + u32(ix)]);
}

// The bias is per output channel, a row of C, added by the GEMM core (gemm.wgsl).
const BIAS_ROWS: bool = HAS_BIAS;
const BIAS_COLS: bool = false;

fn bias_of(batch: u32, m: u32) -> f32 {
    return f32(bias[m]);
}

// Output (m, n) from its accumulator with the bias: activation, residual.
fn store_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32) {
    var i = m * p.ho * p.wo + n;
    if (OUT_TOKENS) {
        i = n * p.cout + m;
    }
    var v = activate(acc, ACT);
    if (HAS_RES) {
        v += f32(res[i]);
    }
    y[i] = TY(v);
}
