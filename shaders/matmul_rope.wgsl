// matmul's epilogue with EVA02's rotary embedding, as ops/rope.rs applies it: batches
// (planes) below rope_below, rows rope_start..rope_start + rope_count (tokens), pairs of
// columns (2i, 2i + 1) of each head (x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin). It
// needs the partner column (`pair`), so it runs on the tiled and coop cores only. A part
// of its own so that a matmul without it declares no tables.

@group(0) @binding(9) var<storage, read> cos_t: array<f32>;   // [rope_count, head_dim]
@group(0) @binding(10) var<storage, read> sin_t: array<f32>;  // [rope_count, head_dim]

// Output (m, n) after the bias, `v`, rotated with its partner column n ^ 1 (`pair`, also
// after its bias; N is even).
fn rotated(batch: u32, m: u32, n: u32, v: f32, pair: f32) -> f32 {
    if (batch >= p.rope_below || m < p.rope_start || m >= p.rope_start + p.rope_count) {
        return v;
    }
    let r = (m - p.rope_start) * p.head_dim + n % p.head_dim;
    let rot = select(pair, -pair, n % 2u == 0u);
    return v * cos_t[r] + rot * sin_t[r];
}
