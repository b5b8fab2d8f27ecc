// matmul's A with each row LayerNorm-ed as the core reads it: A'[m, k] =
// (A[m, k] - mean_m) * inv_m * gamma[k] + beta[k], inv_m = 1 / sqrt(var_m + ln_eps), the
// statistics over the K elements of row m of A before the norm (raw_a: with GATED, SwiGLU's
// product), in f32 and in two passes over the row as the CPU reference. The norm's output
// never goes to memory. Each workgroup computes the statistics of its own rows in
// begin_rows, one row per invocation, into row_stats; `normed` reads them back by the row's
// place in the workgroup's 64-row (or 16-row) block.
// Defines: TW (gamma, beta).

@group(0) @binding(11) var<storage, read> ln_gamma: array<TW>;  // [K]
@group(0) @binding(12) var<storage, read> ln_beta: array<TW>;   // [K]

var<workgroup> row_stats: array<vec2<f32>, 64>;  // (mean, inv) of row m at m % 64

// Sum over row m of (A - shift), squared where `square`.
fn row_sum(batch: u32, m: u32, shift: f32, square: bool) -> f32 {
    var s = 0.0;
    if (VEC_A) {
        var s4 = vec4<f32>();
        for (var k = 0u; k < p.k; k += 4u) {
            let d = raw_a4(batch, m, k) - vec4<f32>(shift);
            s4 += select(d, d * d, square);
        }
        s = s4.x + s4.y + s4.z + s4.w;
    } else {
        for (var k = 0u; k < p.k; k++) {
            let d = raw_a(batch, m, k) - shift;
            s += select(d, d * d, square);
        }
    }
    return s;
}

fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32) {
    for (var r = t; r < rows; r += wg) {
        let m = m0 + r;
        if (m < p.m) {
            let mean = row_sum(batch, m, 0.0, false) / f32(p.k);
            let var_ = row_sum(batch, m, mean, true) / f32(p.k);
            row_stats[m % 64u] = vec2<f32>(mean, inverseSqrt(var_ + p.ln_eps));
        }
    }
}

fn normed(m: u32, k: u32, v: f32) -> f32 {
    let s = row_stats[m % 64u];
    return (v - s.x) * s.y * f32(ln_gamma[k]) + f32(ln_beta[k]);
}

fn normed4(m: u32, k: u32, v: vec4<f32>) -> vec4<f32> {
    let s = row_stats[m % 64u];
    let g = vec4<f32>(f32(ln_gamma[k]), f32(ln_gamma[k + 1u]), f32(ln_gamma[k + 2u]),
        f32(ln_gamma[k + 3u]));
    let b = vec4<f32>(f32(ln_beta[k]), f32(ln_beta[k + 1u]), f32(ln_beta[k + 2u]),
        f32(ln_beta[k + 3u]));
    return (v - s.x) * s.y * g + b;
}
