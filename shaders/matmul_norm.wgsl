// matmul's A with each row LayerNorm-ed as the core reads it: A'[m, k] =
// (A[m, k] - mean_m) * inv_m * gamma[k] + beta[k], inv_m = 1 / sqrt(var_m + ln_eps), the
// statistics over the K elements of row m of A before the norm (raw_a: with GATED, SwiGLU's
// product), in f32. The norm's output never goes to memory. Each workgroup puts the
// statistics of its own rows into row_stats in begin_rows, one row per invocation;
// `normed` reads them back by the row's place in the workgroup's 64-row (or 16-row) block.
// A part that follows defines where they come from:
//   fn row_moments(batch: u32, m: u32) -> vec2<f32>  // (mean, variance) of row m
// matmul_norm_rows.wgsl (two passes over the row, as the CPU reference) or
// matmul_norm_partials.wgsl (the partials the GEMM that wrote A left).
// Defines: TW (gamma, beta).

@group(0) @binding(11) var<storage, read> ln_gamma: array<TW>;  // [K]
@group(0) @binding(12) var<storage, read> ln_beta: array<TW>;   // [K]

var<workgroup> row_stats: array<vec2<f32>, 64>;  // (mean, inv) of row m at m % 64

fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32) {
    for (var r = t; r < rows; r += wg) {
        let m = m0 + r;
        if (m < p.m) {
            let s = row_moments(batch, m);
            row_stats[m % 64u] = vec2<f32>(s.x, inverseSqrt(s.y + p.ln_eps));
        }
    }
}

fn normed(m: u32, k: u32, v: f32) -> f32 {
    let s = row_stats[m % 64u];
    return (v - s.x) * s.y * f32(ln_gamma[k]) + f32(ln_beta[k]);
}

// gamma and beta at k..k + 4 as last read: the tiled core's fills call normed4 for four
// rows at one k in a row, and one read serves them (llvmpipe reads a component at a time).
var<private> weights_k: u32 = 0xffffffffu;
var<private> gamma4: vec4<f32>;
var<private> beta4: vec4<f32>;

fn normed4(m: u32, k: u32, v: vec4<f32>) -> vec4<f32> {
    let s = row_stats[m % 64u];
    if (k != weights_k) {
        weights_k = k;
        gamma4 = vec4<f32>(f32(ln_gamma[k]), f32(ln_gamma[k + 1u]), f32(ln_gamma[k + 2u]),
            f32(ln_gamma[k + 3u]));
        beta4 = vec4<f32>(f32(ln_beta[k]), f32(ln_beta[k + 1u]), f32(ln_beta[k + 2u]),
            f32(ln_beta[k + 3u]));
    }
    return (v - s.x) * s.y * gamma4 + beta4;
}
