// Transposed convolution with kernel == stride (no overlap; 2x2 stride 2 in OT-Drive),
// batch 1, on the GEMM core:
// C[(co, dy, dx), p] = sum_ci W[ci, (co, dy, dx)] * x[ci, p], scattered to
// y[co, iy*s + dy, ix*s + dx] for p = (iy, ix).
// Defines: HAS_BIAS, HAS_RES, VEC_B: bool; ACT: u32; T: element type.

struct Params {
    cin: u32,
    h: u32,
    w: u32,
    cout: u32,
    s: u32,  // kernel size and stride
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;         // [Cin, H, W]
@group(0) @binding(2) var<storage, read> wt: array<T>;        // [Cin, Cout, s, s]
@group(0) @binding(3) var<storage, read> bias: array<T>;      // [Cout]
@group(0) @binding(4) var<storage, read> res: array<T>;       // [Cout, H*s, W*s]
@group(0) @binding(5) var<storage, read_write> y: array<T>;   // [Cout, H*s, W*s]
@group(0) @binding(6) var<storage, read> x4: array<vec4<T>>;  // x, four at a time (VEC_B)

const B_ALONG_K: bool = false;
const VEC_A: bool = false; // A (the weight) runs along m, not k

fn dims() -> vec3<u32> {
    return vec3<u32>(p.cout * p.s * p.s, p.h * p.w, p.cin);
}

// No prologue (the weights are read as they are) and nothing after the tiles.
fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32) {}
fn end_tile(batch: u32, m0: u32, n0: u32, lid: vec3<u32>, acc: array<vec4<f32>, 16>) {}
fn keep_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32, at: u32) {}
fn end_block(batch: u32, m0: u32, n0: u32, t: u32, wg: u32) {}

fn load_a(batch: u32, m: u32, k: u32) -> f32 {
    return f32(wt[k * p.cout * p.s * p.s + m]);
}

fn load_a4(batch: u32, m: u32, k: u32) -> vec4<f32> {
    return vec4<f32>(load_a(batch, m, k), load_a(batch, m, k + 1u),
        load_a(batch, m, k + 2u), load_a(batch, m, k + 3u)); // not called: VEC_A is false
}

// x[k, n..n + 4]: a channel plane starts at a multiple of 4 where VEC_B (H W % 4 == 0).
fn load_b4(batch: u32, k: u32, n: u32) -> vec4<f32> {
    return vec4<f32>(x4[(k * p.h * p.w + n) / 4u]);
}

fn load_b(batch: u32, k: u32, n: u32) -> f32 {
    return f32(x[k * p.h * p.w + n]);
}

// The bias is per output channel, row m's m / s^2, added by the GEMM core (gemm.wgsl).
const BIAS_ROWS: bool = HAS_BIAS;
const BIAS_COLS: bool = false;

fn bias_of(batch: u32, m: u32) -> f32 {
    return f32(bias[m / (p.s * p.s)]);
}

// Output (m, n) from its accumulator with the bias: activation, residual.
fn store_c(batch: u32, m: u32, n: u32, acc: f32, pair: f32) {
    let taps = p.s * p.s;
    let co = m / taps;
    let oy = (n / p.w) * p.s + (m % taps) / p.s;
    let ox = (n % p.w) * p.s + m % p.s;
    let i = (co * p.h * p.s + oy) * p.w * p.s + ox;
    var v = activate(acc, ACT);
    if (HAS_RES) {
        v += f32(res[i]);
    }
    y[i] = T(v);
}
