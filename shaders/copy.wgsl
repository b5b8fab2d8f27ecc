// Strided 2-D copy, the data movement between ops:
// y[dst_off + r * dst_stride + c] = x[src_off + r * src_stride + c]          (plain)
// y[dst_off + c * dst_stride + r] = x[src_off + r * src_stride + c]          (TRANSPOSE)
// for r < rows, c < cols. One invocation per element. Defines: TRANSPOSE: bool, T: the
// element type, or four of them (vec4, or vec2<u32> for f16) where columns, strides and
// offsets are counted in fours (layout.rs picks it where they all divide by 4).

struct Params {
    rows: u32,
    cols: u32,
    src_stride: u32,
    src_off: u32,
    dst_stride: u32,
    dst_off: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;
@group(0) @binding(2) var<storage, read_write> y: array<T>;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let e = flat_group(wid, nwg) * 256u + lid;
    if (e >= p.rows * p.cols) {
        return;
    }
    var r = e / p.cols;
    var c = e % p.cols;
    if (TRANSPOSE) {
        // Walk the output contiguously: e indexes (c, r).
        c = e / p.rows;
        r = e % p.rows;
        y[p.dst_off + c * p.dst_stride + r] = x[p.src_off + r * p.src_stride + c];
    } else {
        y[p.dst_off + r * p.dst_stride + c] = x[p.src_off + r * p.src_stride + c];
    }
}
