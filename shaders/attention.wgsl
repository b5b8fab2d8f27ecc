// Fused multi-head attention with online softmax: no [Nq, Nk] score matrix in memory.
// o[i, h] = sum_j softmax_j(q[i, h] . k[j, h] * scale, masked) v[j, h]
// Mask (optional): mask[i, j] > 0.5 hides key j from query i; a row whose keys are all
// hidden attends to every key (Mask2Former's rule).
// Defines: HEAD_DIM: u32 (a multiple of 4), HAS_MASK: bool, TQ (q, o), TKV (k, v), TM (mask),
// Q_HALF: bool (TQ is f16).
// Followed by attention_stats.wgsl (the rows, tiled and cooperative kernels also write
// their output rows' statistics) or attention_no_stats.wgsl, and by attention_q.wgsl (the
// split kernel's queries as stored) or attention_q_proj.wgsl (computed in the kernel).

struct Params {
    nq: u32,
    nk: u32,
    heads: u32,
    scale: f32,
    k: u32,  // the width of the queries' input (attention_q_proj.wgsl)
    ln_eps: f32,  // its norm's epsilon (attention_q_proj.wgsl)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<TQ>;        // [nq, heads * HEAD_DIM]
@group(0) @binding(2) var<storage, read> k: array<TKV>;       // [nk, heads * HEAD_DIM]
@group(0) @binding(3) var<storage, read> v: array<TKV>;       // [nk, heads * HEAD_DIM]
@group(0) @binding(4) var<storage, read> mask: array<TM>;     // [nq, nk]
@group(0) @binding(5) var<storage, read_write> o: array<TQ>;  // [nq, heads * HEAD_DIM]

fn hidden(i: u32, j: u32) -> bool {
    return f32(mask[i * p.nk + j]) > 0.5;
}

// Whether query i must apply its mask: false when every key is hidden.
fn row_uses_mask(i: u32) -> bool {
    if (!HAS_MASK) {
        return false;
    }
    for (var j = 0u; j < p.nk; j++) {
        if (!hidden(i, j)) {
            return true;
        }
    }
    return false;
}

// ---- attn_rows: one query per invocation, 64 queries per workgroup, keys in tiles of
// ---- 16 through workgroup memory; head vectors as vec4 so they stay in registers.
// ---- Grid: (ceil(nq / 64), heads, 1). HEAD_DIM must be a multiple of 4.
const ROWS_WG: u32 = 64u;
const KEY_TILE: u32 = 16u;
const HD4: u32 = HEAD_DIM / 4u;
var<workgroup> k_tile: array<vec4<f32>, KEY_TILE * HD4>;
var<workgroup> v_tile: array<vec4<f32>, KEY_TILE * HD4>;

fn load4_q(base: u32) -> vec4<f32> {
    return vec4<f32>(f32(q[base]), f32(q[base + 1u]), f32(q[base + 2u]), f32(q[base + 3u]));
}

fn load4_k(base: u32) -> vec4<f32> {
    return vec4<f32>(f32(k[base]), f32(k[base + 1u]), f32(k[base + 2u]), f32(k[base + 3u]));
}

fn load4_v(base: u32) -> vec4<f32> {
    return vec4<f32>(f32(v[base]), f32(v[base + 1u]), f32(v[base + 2u]), f32(v[base + 3u]));
}

@compute @workgroup_size(64)
fn attn_rows(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let h = wid.y;
    let i = wid.x * ROWS_WG + lid;
    let width = p.heads * HEAD_DIM;
    let live = i < p.nq;
    var qv: array<vec4<f32>, HD4>;
    var acc: array<vec4<f32>, HD4>;
    var m = -3.4e38;
    var l = 0.0;
    var masked = false;
    if (live) {
        for (var c = 0u; c < HD4; c++) {
            qv[c] = load4_q(i * width + h * HEAD_DIM + 4u * c) * p.scale;
        }
        masked = row_uses_mask(i);
    }
    for (var j0 = 0u; j0 < p.nk; j0 += KEY_TILE) {
        for (var e = lid; e < KEY_TILE * HD4; e += ROWS_WG) {
            let j = j0 + e / HD4;
            var kv = vec4<f32>();
            var vv = vec4<f32>();
            if (j < p.nk) {
                let src = j * width + h * HEAD_DIM + 4u * (e % HD4);
                kv = load4_k(src);
                vv = load4_v(src);
            }
            k_tile[e] = kv;
            v_tile[e] = vv;
        }
        workgroupBarrier();
        if (live) {
            let count = min(KEY_TILE, p.nk - j0);
            for (var jj = 0u; jj < count; jj++) {
                if (masked && hidden(i, j0 + jj)) {
                    continue;
                }
                var s = 0.0;
                for (var c = 0u; c < HD4; c++) {
                    s += dot(qv[c], k_tile[jj * HD4 + c]);
                }
                let m_new = max(m, s);
                let corr = exp(m - m_new);
                let w = exp(s - m_new);
                l = l * corr + w;
                for (var c = 0u; c < HD4; c++) {
                    acc[c] = acc[c] * corr + w * v_tile[jj * HD4 + c];
                }
                m = m_new;
            }
        }
        workgroupBarrier();
    }
    if (live) {
        var sum = 0.0;
        for (var c = 0u; c < HD4; c++) {
            let r = acc[c] / l;
            let b = i * width + h * HEAD_DIM + 4u * c;
            o[b] = TQ(r.x);
            o[b + 1u] = TQ(r.y);
            o[b + 2u] = TQ(r.z);
            o[b + 3u] = TQ(r.w);
            // The values as stored, for the statistics.
            acc[c] = stored_q4(r);
            sum += dot(acc[c], vec4<f32>(1.0));
        }
        if (HAS_STATS) {
            let mean = sum / f32(HEAD_DIM);
            var m2 = 0.0;
            for (var c = 0u; c < HD4; c++) {
                let e = acc[c] - vec4<f32>(mean);
                m2 += dot(e, e);
            }
            put_stats(i, h, vec2<f32>(mean, m2));
        }
    }
}

// ---- attn_split: one query per workgroup of 256; invocations take keys lid, lid + 256,
// ---- ... and merge their partial softmax states. For few queries against many keys.
// ---- Grid: (nq, heads, 1).
// Uses wg_sum and wg_max from reduce.wgsl.
var<workgroup> open_row: atomic<u32>;

@compute @workgroup_size(256)
fn attn_split(@builtin(local_invocation_index) lid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let i = wid.x;
    let h = wid.y;
    let width = p.heads * HEAD_DIM;
    var masked = false;
    if (HAS_MASK) {
        // Any open key in this row? Every invocation scans its share.
        if (lid == 0u) {
            atomicStore(&open_row, 0u);
        }
        workgroupBarrier();
        for (var j = lid; j < p.nk; j += 256u) {
            if (!hidden(i, j)) {
                atomicStore(&open_row, 1u);
                break;
            }
        }
        workgroupBarrier();
        masked = atomicLoad(&open_row) == 1u;
    }
    begin_query(i, h, lid);
    var qv: array<vec4<f32>, HD4>;
    var acc: array<vec4<f32>, HD4>;
    for (var c = 0u; c < HD4; c++) {
        qv[c] = query4(i, h, c) * p.scale;
    }
    var m = -3.4e38;
    var l = 0.0;
    for (var j = lid; j < p.nk; j += 256u) {
        if (masked && hidden(i, j)) {
            continue;
        }
        let base = j * width + h * HEAD_DIM;
        var s = 0.0;
        for (var c = 0u; c < HD4; c++) {
            s += dot(qv[c], load4_k(base + 4u * c));
        }
        let m_new = max(m, s);
        let corr = exp(m - m_new);
        let w = exp(s - m_new);
        l = l * corr + w;
        for (var c = 0u; c < HD4; c++) {
            acc[c] = acc[c] * corr + w * load4_v(base + 4u * c);
        }
        m = m_new;
    }
    // Merge: rescale every partial state to the common max, then sum.
    let m_all = wg_max(m, lid);
    let scale_to_all = exp(m - m_all);
    let l_all = wg_sum(l * scale_to_all, lid);
    for (var c = 0u; c < HD4; c++) {
        let part = acc[c] * scale_to_all;
        let b = i * width + h * HEAD_DIM + 4u * c;
        let x = wg_sum(part.x, lid);
        let y = wg_sum(part.y, lid);
        let z = wg_sum(part.z, lid);
        let ww = wg_sum(part.w, lid);
        if (lid == 0u) {
            o[b] = TQ(x / l_all);
            o[b + 1u] = TQ(y / l_all);
            o[b + 2u] = TQ(z / l_all);
            o[b + 3u] = TQ(ww / l_all);
        }
    }
}
