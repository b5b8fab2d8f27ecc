// layer_norm_subgroup.wgsl's kernel with its output pass four elements at a time: x (and
// the gate) read again through a read4 part (V4, widen4), gamma and beta four per read, y
// written as vec4; dim a multiple of 4 and x, gate and y starting 16-byte aligned
// (layer_norm.rs picks it only then). The statistics are main_sg's (sg_row_stats, element
// by element in its order), so that every output is bit for bit main_sg's; lane l of the
// output pass takes quads l, l + SG, ...
// Follows layer_norm.wgsl (its Params, bindings and load_x), layer_norm_subgroup.wgsl
// (sg_row_stats) and a read4 part.
// Defines: T (x, gate), TW (gamma, beta), TY (y), GATED: bool.

@group(0) @binding(6) var<storage, read> x4: array<V4>;              // x as [rows, dim / 4]
@group(0) @binding(7) var<storage, read> gate4: array<V4>;           // gate, likewise (GATED)
@group(0) @binding(8) var<storage, read_write> y4: array<vec4<TY>>;  // y, likewise

// Quad i of the rows being normalised.
fn load_x4(i: u32) -> vec4<f32> {
    let v = widen4(x4[i]);
    if (GATED) {
        return vec4<f32>(silu(v.x), silu(v.y), silu(v.z), silu(v.w)) * widen4(gate4[i]);
    }
    return v;
}

// gamma (column 0) and beta (column 1) at k .. k + 4.
fn affine4(k: u32) -> mat2x4<f32> {
    return mat2x4<f32>(
        vec4<f32>(f32(gamma[k]), f32(gamma[k + 1u]), f32(gamma[k + 2u]), f32(gamma[k + 3u])),
        vec4<f32>(f32(beta[k]), f32(beta[k + 1u]), f32(beta[k + 2u]), f32(beta[k + 3u])));
}

@compute @workgroup_size(64)
fn main_sg4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) nsg: u32,
            @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg: u32) {
    let row = flat_group(wid, nwg) * nsg + sid;
    // A surplus subgroup runs on row 0 and writes nothing, as in main_sg.
    let live = row < p.rows;
    let base = select(0u, row, live) * p.dim;
    let st = sg_row_stats(base, lane, sg);
    let mean = st.x;
    let inv = st.y;
    let quads = p.dim / 4u;
    let base4 = base / 4u;
    if (live) {
        for (var i = lane; i < quads; i += sg) {
            let v = (load_x4(base4 + i) - mean) * inv;
            let w = affine4(4u * i);
            y4[base4 + i] = vec4<TY>(v * w[0] + w[1]);
        }
    }
}
