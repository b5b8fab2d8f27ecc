// ---- attn_tiled: flash attention with the GEMM core's register blocking, for the plain
// ---- path. 64 queries of one head per workgroup of 8x8 invocations; keys in tiles of 32
// ---- through workgroup memory. Per tile:
//   S [64 q, 32 keys] = Q K^T * scale   invocation (lx, ly): queries 8 ly.., keys 4 lx..
//   row max over the tile, rescale      across the row's 8-wide subgroup (rows8_max)
//                                       where it shares rows, else every invocation
//                                       reads its 8 rows' whole tile of S
//   P = exp(S - m), O = O * corr        P into workgroup memory (where S was)
//   O [64 q, HEAD_DIM] += P V           invocation: queries 8 ly.., columns 4 DV lx..
// Each of the 8 invocations sharing a row sums P over its own 4 keys of every tile (the
// same running max, so the partial sums agree); they are added once at the end.
// Hidden keys (masked, or past nk) get the score HIDDEN and weight 0.
// Grid: (ceil(nq / 64), heads, 1). HEAD_DIM: 32 or 64 (workgroup memory is 32 KiB at 64).
// Uses load4_v, hidden and row_uses_mask from attention.wgsl, and a rows8 part: where
// 8-wide subgroups share them (rows8_broadcast.wgsl), the row-shared reads of Q and P
// go once per subgroup, and S is not stored for the row max.
const FT_ROWS: u32 = 64u;
const FT_KEYS: u32 = 32u;
const DV: u32 = HEAD_DIM / 32u;      // vec4 of O columns per invocation
const HIDDEN: f32 = -3.4e38;         // below any real score

var<workgroup> ft_q: array<vec4<f32>, HEAD_DIM * 16u>;   // [d][query / 4]
// K as [d][key / 4], then V as [key][d / 4].
var<workgroup> ft_kv: array<vec4<f32>, HEAD_DIM * 8u>;
var<workgroup> ft_s: array<vec4<f32>, FT_KEYS * 16u>;    // [key][query / 4]: S, then P

fn q_at(i: u32, col: u32) -> f32 {
    if (i < p.nq) {
        return f32(q[i * p.heads * HEAD_DIM + col]);
    }
    return 0.0;
}

fn k_at(j: u32, col: u32) -> f32 {
    if (j < p.nk) {
        return f32(k[j * p.heads * HEAD_DIM + col]);
    }
    return 0.0;
}

// Rows 8 ly .. 8 ly + 7 at element `at` of ft_q or ft_s (two vec4 from `at`), read by
// every invocation or, with `share`, once per subgroup.
fn q_rows(at: u32, lx: u32, share: bool) -> array<vec4<f32>, 2> {
    if (share) {
        return rows8_broadcast(ft_q[at + lx / 4u][lx % 4u]);
    }
    return array<vec4<f32>, 2>(ft_q[at], ft_q[at + 1u]);
}

fn s_rows(at: u32, lx: u32, share: bool) -> array<vec4<f32>, 2> {
    if (share) {
        return rows8_broadcast(ft_s[at + lx / 4u][lx % 4u]);
    }
    return array<vec4<f32>, 2>(ft_s[at], ft_s[at + 1u]);
}

fn max4(v: vec4<f32>) -> f32 {
    return max(max(v.x, v.y), max(v.z, v.w));
}

// Invocation (lx, ly)'s block of S or P (s[r]: row 8 ly + r at keys 4 lx + 0..3) into
// ft_s, transposed to its [key][query / 4] layout.
fn store_block(s: array<vec4<f32>, 8>, lx: u32, ly: u32) {
    for (var c = 0u; c < 4u; c++) {
        let at = (4u * lx + c) * 16u + 2u * ly;
        ft_s[at] = vec4<f32>(s[0][c], s[1][c], s[2][c], s[3][c]);
        ft_s[at + 1u] = vec4<f32>(s[4][c], s[5][c], s[6][c], s[7][c]);
    }
}

// Per-row steps, called once per row with the row as a literal rather than from a loop:
// llvmpipe does not unroll a loop over the rows whose body is this large, and a private
// array indexed by a loop variable (s, acc) then lives in per-lane scratch memory for
// the whole kernel, its inner loops included (Mesa 22.3: 1.3 times as long).

// Row i's scores at keys j..j + 3, scaled, or HIDDEN where hidden (masked, or past nk).
fn scaled_or_hidden(s: vec4<f32>, i: u32, j: u32, masked: bool) -> vec4<f32> {
    var out = s;
    for (var c = 0u; c < 4u; c++) {
        let off = j + c >= p.nk || (masked && hidden(i, j + c));
        out[c] = select(s[c] * p.scale, HIDDEN, off);
    }
    return out;
}

// The weights exp(s - m) of a row's scores s against its running max m, 0 where hidden.
fn weights(s: vec4<f32>, m: f32) -> vec4<f32> {
    return select(exp(s - vec4<f32>(m)), vec4<f32>(), s <= vec4<f32>(HIDDEN));
}

// Row 8 ly + r of the block (at: lx, ly, q0), columns c0 + 4 c..: its accumulators over
// its sum (the 8 shares in ft_s) stored to o, and kept in acc as stored for the
// statistics; this invocation's share of their sum goes to ft_q (Q is read no more).
fn finish_row(acc: ptr<function, array<vec4<f32>, 8u * DV>>, r: u32, at: vec3<u32>, c0: u32) {
    let lx = at.x;
    let ly = at.y;
    let i = at.z + 8u * ly + r;
    var l = 0.0;
    for (var x = 0u; x < 8u; x++) {
        l += ft_s[x * 64u + 8u * ly + r].x;
    }
    var sum = 0.0;
    for (var c = 0u; c < DV; c++) {
        let v4 = (*acc)[r * DV + c] / l;
        if (i < p.nq) {
            let b = i * p.heads * HEAD_DIM + c0 + 4u * c;
            o[b] = TQ(v4.x);
            o[b + 1u] = TQ(v4.y);
            o[b + 2u] = TQ(v4.z);
            o[b + 3u] = TQ(v4.w);
        }
        let y = stored_q4(v4);
        (*acc)[r * DV + c] = y;
        sum += dot(y, vec4<f32>(1.0));
    }
    if (HAS_STATS) {
        ft_q[(8u * ly + r) * 8u + lx] = vec4<f32>(sum);
    }
}

// This invocation's share of row 8 ly + r's M2 about its mean (in ft_s), into ft_q.
fn row_m2(acc: ptr<function, array<vec4<f32>, 8u * DV>>, r: u32, lx: u32, ly: u32) {
    let mu = vec4<f32>(ft_s[8u * ly + r].x);
    var q2 = 0.0;
    for (var c = 0u; c < DV; c++) {
        let e = (*acc)[r * DV + c] - mu;
        q2 += dot(e, e);
    }
    ft_q[(8u * ly + r) * 8u + lx] = vec4<f32>(q2);
}

@compute @workgroup_size(8, 8)
fn attn_tiled(@builtin(local_invocation_id) lid: vec3<u32>,
              @builtin(workgroup_id) wid: vec3<u32>) {
    let lx = lid.x;
    let ly = lid.y;
    let t = ly * 8u + lx;
    let share = rows8_can_share(lid);
    let q0 = wid.x * FT_ROWS;
    let col0 = wid.y * HEAD_DIM;
    let width = p.heads * HEAD_DIM;

    // Q once, dims fastest so neighbouring invocations read neighbouring columns; and
    // whether each row applies its mask, parked in ft_kv until every row has read its own.
    for (var e = t; e < HEAD_DIM * 16u; e += 64u) {
        let d = e % HEAD_DIM;
        let i = q0 + (e / HEAD_DIM) * 4u;
        ft_q[d * 16u + e / HEAD_DIM] = vec4<f32>(q_at(i, col0 + d), q_at(i + 1u, col0 + d),
            q_at(i + 2u, col0 + d), q_at(i + 3u, col0 + d));
    }
    ft_kv[t] = vec4<f32>(select(0.0, 1.0, q0 + t < p.nq && row_uses_mask(q0 + t)));
    workgroupBarrier();
    var masked: array<bool, 8>;
    for (var r = 0u; r < 8u; r++) {
        masked[r] = ft_kv[8u * ly + r].x > 0.5;
    }
    workgroupBarrier();

    var m_lo = vec4<f32>(HIDDEN);   // running max of rows 8 ly + 0..3
    var m_hi = vec4<f32>(HIDDEN);   // rows 8 ly + 4..7
    var l_lo = vec4<f32>();         // this invocation's share of the row sums
    var l_hi = vec4<f32>();
    var acc: array<vec4<f32>, 8u * DV>; // [row r][column vec4 c] = acc[r * DV + c]
    for (var j0 = 0u; j0 < p.nk; j0 += FT_KEYS) {
        // K tile, dims fastest.
        for (var e = t; e < HEAD_DIM * 8u; e += 64u) {
            let d = e % HEAD_DIM;
            let j = j0 + (e / HEAD_DIM) * 4u;
            ft_kv[d * 8u + e / HEAD_DIM] = vec4<f32>(k_at(j, col0 + d), k_at(j + 1u, col0 + d),
                k_at(j + 2u, col0 + d), k_at(j + 3u, col0 + d));
        }
        workgroupBarrier();
        // S block: s[r] holds row 8 ly + r at keys 4 lx + 0..3.
        var s: array<vec4<f32>, 8>;
        for (var d = 0u; d < HEAD_DIM; d++) {
            let qs = q_rows(d * 16u + 2u * ly, lx, share);
            let qa = qs[0];
            let qb = qs[1];
            let kk = ft_kv[d * 8u + lx];
            for (var r = 0u; r < 4u; r++) {
                s[r] = fma(vec4<f32>(qa[r]), kk, s[r]);
                s[r + 4u] = fma(vec4<f32>(qb[r]), kk, s[r + 4u]);
            }
        }
        if (HAS_MASK || j0 + FT_KEYS > p.nk) {
            let i = q0 + 8u * ly;
            let j = j0 + 4u * lx;
            s[0] = scaled_or_hidden(s[0], i, j, masked[0]);
            s[1] = scaled_or_hidden(s[1], i + 1u, j, masked[1]);
            s[2] = scaled_or_hidden(s[2], i + 2u, j, masked[2]);
            s[3] = scaled_or_hidden(s[3], i + 3u, j, masked[3]);
            s[4] = scaled_or_hidden(s[4], i + 4u, j, masked[4]);
            s[5] = scaled_or_hidden(s[5], i + 5u, j, masked[5]);
            s[6] = scaled_or_hidden(s[6], i + 6u, j, masked[6]);
            s[7] = scaled_or_hidden(s[7], i + 7u, j, masked[7]);
        } else {
            for (var r = 0u; r < 8u; r++) {
                s[r] *= p.scale;
            }
        }
        // Row max over the whole tile: across the row's subgroup where it has one, else
        // through ft_s. Either way the same maxima (max is exact in any order). V
        // replaces K meanwhile.
        var mx_lo = m_lo;
        var mx_hi = m_hi;
        if (share) {
            mx_lo = max(mx_lo, rows8_max(vec4<f32>(max4(s[0]), max4(s[1]), max4(s[2]), max4(s[3]))));
            mx_hi = max(mx_hi, rows8_max(vec4<f32>(max4(s[4]), max4(s[5]), max4(s[6]), max4(s[7]))));
        } else {
            store_block(s, lx, ly);
        }
        workgroupBarrier();
        if (!share) {
            for (var j = 0u; j < FT_KEYS; j++) {
                let sj = s_rows(j * 16u + 2u * ly, lx, false);
                mx_lo = max(mx_lo, sj[0]);
                mx_hi = max(mx_hi, sj[1]);
            }
        }
        for (var e = t; e < FT_KEYS * HD4; e += 64u) {
            let j = j0 + e / HD4;
            var vv = vec4<f32>();
            if (j < p.nk) {
                vv = load4_v(j * width + col0 + 4u * (e % HD4));
            }
            ft_kv[e] = vv;
        }
        workgroupBarrier();
        // Weights of this invocation's block, and the rescale of what came before.
        let corr_lo = exp(m_lo - mx_lo);
        let corr_hi = exp(m_hi - mx_hi);
        m_lo = mx_lo;
        m_hi = mx_hi;
        l_lo *= corr_lo;
        l_hi *= corr_hi;
        s[0] = weights(s[0], m_lo.x);
        s[1] = weights(s[1], m_lo.y);
        s[2] = weights(s[2], m_lo.z);
        s[3] = weights(s[3], m_lo.w);
        s[4] = weights(s[4], m_hi.x);
        s[5] = weights(s[5], m_hi.y);
        s[6] = weights(s[6], m_hi.z);
        s[7] = weights(s[7], m_hi.w);
        let one = vec4<f32>(1.0);
        l_lo += vec4<f32>(dot(s[0], one), dot(s[1], one), dot(s[2], one), dot(s[3], one));
        l_hi += vec4<f32>(dot(s[4], one), dot(s[5], one), dot(s[6], one), dot(s[7], one));
        let corr = array<f32, 8>(corr_lo.x, corr_lo.y, corr_lo.z, corr_lo.w,
                                 corr_hi.x, corr_hi.y, corr_hi.z, corr_hi.w);
        for (var e = 0u; e < 8u * DV; e++) {
            acc[e] *= corr[e / DV];
        }
        store_block(s, lx, ly);
        workgroupBarrier();
        // O += P V.
        for (var j = 0u; j < FT_KEYS; j++) {
            let pj = s_rows(j * 16u + 2u * ly, lx, share);
            let pa = pj[0];
            let pb = pj[1];
            for (var c = 0u; c < DV; c++) {
                let vv = ft_kv[j * HD4 + lx * DV + c];
                for (var r = 0u; r < 4u; r++) {
                    acc[r * DV + c] = fma(vec4<f32>(pa[r]), vv, acc[r * DV + c]);
                    acc[(r + 4u) * DV + c] = fma(vec4<f32>(pb[r]), vv, acc[(r + 4u) * DV + c]);
                }
            }
        }
        workgroupBarrier();
    }
    // Row sums: the 8 shares of each row, through ft_s.
    for (var r = 0u; r < 4u; r++) {
        ft_s[lx * 64u + 8u * ly + r] = vec4<f32>(l_lo[r]);
        ft_s[lx * 64u + 8u * ly + r + 4u] = vec4<f32>(l_hi[r]);
    }
    workgroupBarrier();
    let at = vec3<u32>(lx, ly, q0);
    let c0 = col0 + 4u * lx * DV;
    finish_row(&acc, 0u, at, c0);
    finish_row(&acc, 1u, at, c0);
    finish_row(&acc, 2u, at, c0);
    finish_row(&acc, 3u, at, c0);
    finish_row(&acc, 4u, at, c0);
    finish_row(&acc, 5u, at, c0);
    finish_row(&acc, 6u, at, c0);
    finish_row(&acc, 7u, at, c0);
    if (HAS_STATS) {
        // Row t of the block: the mean from its 8 shares, then its M2 the same way (rows
        // past nq hold nothing anyone keeps).
        workgroupBarrier();
        var total = 0.0;
        for (var x = 0u; x < 8u; x++) {
            total += ft_q[t * 8u + x].x;
        }
        let mean = total / f32(HEAD_DIM);
        ft_s[t] = vec4<f32>(mean);
        workgroupBarrier();
        row_m2(&acc, 0u, lx, ly);
        row_m2(&acc, 1u, lx, ly);
        row_m2(&acc, 2u, lx, ly);
        row_m2(&acc, 3u, lx, ly);
        row_m2(&acc, 4u, lx, ly);
        row_m2(&acc, 5u, lx, ly);
        row_m2(&acc, 6u, lx, ly);
        row_m2(&acc, 7u, lx, ly);
        workgroupBarrier();
        var m2 = 0.0;
        for (var x = 0u; x < 8u; x++) {
            m2 += ft_q[t * 8u + x].x;
        }
        if (q0 + t < p.nq) {
            put_stats(q0 + t, wid.y, vec2<f32>(mean, m2));
        }
    }
}
