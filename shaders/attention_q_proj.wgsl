// attn_split's queries computed in the kernel from their Linear layer's input, which q
// (binding 1) then holds, [nq, K]: q'[i, n] = x'[i, :] . w[n, :] (+ bias[n]), with x' the
// input as it is, plus a tensor of its shape (Q_ADD: a position embedding), or each row
// LayerNorm-ed (Q_NORM), rounded to TQ as the GEMM that computes them stores them.
// The arithmetic is the plain GEMM core's (gemm.wgsl's gemm_plain with matmul.wgsl's
// loads), in its order, so that the queries are the same bits: products summed one k at a
// time in f32, then the bias; the norm's statistics in two passes over the row
// (matmul_norm_rows.wgsl), applied as matmul_norm.wgsl's `normed`.
// Defines: Q_ADD, Q_NORM, Q_BIAS: bool; TW (w, bias, gamma, beta), TADD (the added tensor).

@group(0) @binding(7) var<storage, read> q_w: array<TW>;       // [heads * HEAD_DIM, K]
@group(0) @binding(8) var<storage, read> q_bias: array<TW>;    // [heads * HEAD_DIM] (Q_BIAS)
@group(0) @binding(9) var<storage, read> q_add: array<TADD>;   // [nq, K] (Q_ADD)
@group(0) @binding(10) var<storage, read> q_gamma: array<TW>;  // [K] (Q_NORM)
@group(0) @binding(11) var<storage, read> q_beta: array<TW>;   // [K] (Q_NORM)

// The head's HEAD_DIM queries as stored, then read back by every invocation. They are
// kept as TQ, converted as the GEMM's store converts them and read back as the attention
// reads q: f32(TQ(x)) in registers is another operation (lavapipe's Mesa 26 rounds it
// otherwise than a conversion for a store).
var<workgroup> q_head: array<TQ, HEAD_DIM>;

// x[i, k] before the norm.
fn q_input(i: u32, k: u32) -> f32 {
    let j = i * p.k + k;
    let v = f32(q[j]);
    if (Q_ADD) {
        return v + f32(q_add[j]);
    }
    return v;
}

// Sum over row i of (x - shift), squared where `square`.
fn q_input_sum(i: u32, shift: f32, square: bool) -> f32 {
    var s = 0.0;
    for (var k = 0u; k < p.k; k++) {
        let d = q_input(i, k) - shift;
        s += select(d, d * d, square);
    }
    return s;
}

// Invocation lid < HEAD_DIM computes column h * HEAD_DIM + lid of query i.
fn begin_query(i: u32, h: u32, lid: u32) {
    if (lid < HEAD_DIM) {
        var mean = 0.0;
        var inv = 1.0;
        if (Q_NORM) {
            mean = q_input_sum(i, 0.0, false) / f32(p.k);
            inv = inverseSqrt(q_input_sum(i, mean, true) / f32(p.k) + p.ln_eps);
        }
        let n = h * HEAD_DIM + lid;
        var acc = 0.0;
        for (var k = 0u; k < p.k; k++) {
            var a = q_input(i, k);
            if (Q_NORM) {
                a = (a - mean) * inv * f32(q_gamma[k]) + f32(q_beta[k]);
            }
            acc += a * f32(q_w[n * p.k + k]);
        }
        if (Q_BIAS) {
            acc += f32(q_bias[n]);
        }
        q_head[lid] = TQ(acc);
    }
    workgroupBarrier();
}

fn query4(i: u32, h: u32, c: u32) -> vec4<f32> {
    return vec4<f32>(f32(q_head[4u * c]), f32(q_head[4u * c + 1u]), f32(q_head[4u * c + 2u]),
        f32(q_head[4u * c + 3u]));
}
