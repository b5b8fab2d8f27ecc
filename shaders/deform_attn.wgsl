// Multi-scale deformable attention (Deformable DETR), sampling as
// grid_sample(bilinear, padding zeros, align_corners=False).
// Defines: HEAD_DIM (a multiple of 4), T (value/offset/logit/output type), LANES (the
// invocations of one query and head, dividing HEAD_DIM / 4).
// LANES invocations per (query, head), lane l summing channel quads l, l + LANES, ...:
//   w_j  = softmax_j(logits[q, h, j]) over j = level * points + point
//   loc  = ref[q] + offsets[q, h, level, point] / (W_l, H_l)
//   out[q, h] = sum_j w_j * bilinear(value_l[:, h], loc * (W_l, H_l) - 0.5)
// Corners outside a level's map read zero.
// The value and output bindings, and the access to four channels of them, come from a
// part: deform_attn_scalar.wgsl (one element at a time, any dtype and alignment) or
// deform_attn_vec4.wgsl (four at a time, with a read4 part).

const MAX_LEVELS: u32 = 4u;
const VEC: u32 = HEAD_DIM / 4u;
// Channel quads per invocation.
const PER: u32 = VEC / LANES;

struct Params {
    nq: u32,      // queries
    heads: u32,
    levels: u32,  // <= MAX_LEVELS
    points: u32,  // per level
    // Query q's offsets start at off.y + q * off.x, its logits at lg.y + q * lg.x: two
    // tensors of their own rows, or one row holding both (one GEMM's output).
    off: vec2<u32>,
    lg: vec2<u32>,
    // Value row r's channels start at val.y + r * val.x: a tensor of its own rows, or the
    // first columns of the GEMM output that holds the offsets and logits too.
    val: vec2<u32>,
    lvl: array<vec4<u32>, MAX_LEVELS>,  // (H_l, W_l, first value row, 0)
}

@group(0) @binding(0) var<uniform> p: Params;
// binding 1: value, [sum H_l W_l] rows of heads * HEAD_DIM channels at `val`, in the part
@group(0) @binding(2) var<storage, read> offsets: array<T>;   // per query [heads, levels, points, 2] (x, y)
@group(0) @binding(3) var<storage, read> logits: array<T>;    // per query [heads, levels * points]
@group(0) @binding(4) var<storage, read> refs: array<f32>;    // [nq, 2] (x, y) in [0, 1]
// binding 5: out [nq, heads * HEAD_DIM], in the part

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 64u + lid;
    if (i >= p.nq * p.heads * LANES) {
        return;
    }
    let lane = i % LANES;
    let qh = i / LANES;
    let q = qh / p.heads;
    let h = qh % p.heads;
    let lp = p.levels * p.points;
    let lbase = p.lg.y + q * p.lg.x + h * lp;
    let obase = p.off.y + q * p.off.x + h * lp * 2u;
    var mx = -3.4e38;
    for (var j = 0u; j < lp; j++) {
        mx = max(mx, f32(logits[lbase + j]));
    }
    var den = 0.0;
    for (var j = 0u; j < lp; j++) {
        den += exp(f32(logits[lbase + j]) - mx);
    }
    let row_len = p.heads * HEAD_DIM;
    // This lane's first channel: its quads are LANES apart.
    let col = h * HEAD_DIM + 4u * lane;
    let rx = refs[2u * q];
    let ry = refs[2u * q + 1u];
    var acc: array<vec4<f32>, PER>;
    for (var l = 0u; l < p.levels; l++) {
        let hl = p.lvl[l].x;
        let wl = p.lvl[l].y;
        let start = p.lvl[l].z;
        let fw = f32(wl);
        let fh = f32(hl);
        for (var pt = 0u; pt < p.points; pt++) {
            let j = l * p.points + pt;
            let a = exp(f32(logits[lbase + j]) - mx) / den;
            let o = obase + j * 2u;
            // Clamped so that the float-to-int conversion stays defined; every corner of
            // a point beyond [-1, W] is outside the map either way.
            let x = clamp((rx + f32(offsets[o]) / fw) * fw - 0.5, -2.0, fw + 1.0);
            let y = clamp((ry + f32(offsets[o + 1u]) / fh) * fh - 0.5, -2.0, fh + 1.0);
            let x0 = floor(x);
            let y0 = floor(y);
            let fx = x - x0;
            let fy = y - y0;
            for (var c = 0u; c < 4u; c++) {
                let cx = i32(x0) + i32(c & 1u);
                let cy = i32(y0) + i32(c >> 1u);
                if (cx < 0 || cy < 0 || cx >= i32(wl) || cy >= i32(hl)) {
                    continue;
                }
                let wx = select(1.0 - fx, fx, (c & 1u) == 1u);
                let wy = select(1.0 - fy, fy, (c >> 1u) == 1u);
                let base = p.val.y + (start + u32(cy) * wl + u32(cx)) * p.val.x + col;
                let wgt = a * wx * wy;
                for (var v = 0u; v < PER; v++) {
                    acc[v] += wgt * load4(base + 4u * LANES * v);
                }
            }
        }
    }
    let ob = q * row_len + col;
    for (var v = 0u; v < PER; v++) {
        store4(ob + 4u * LANES * v, acc[v]);
    }
}
