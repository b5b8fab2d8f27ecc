// A ViT's token rows from its patch embedding, one dispatch (tokens.rs):
//   y[0, c] = cls[c] + pos[0, c],  y[r, c] = patches[r - 1, c] + pos[r, c]  (r >= 1),
// each sum rounded to T as the add writes it, then stored as TY (the residual stream's
// f32, where it is one). Defines: T, TY; HALF: bool (T is f16, TY f32: the rounding is
// done on the bits, as_stored in common.wgsl). One invocation per element.

struct Params {
    rows: u32,  // 1 + patches
    cols: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cls: array<T>;      // [cols]
@group(0) @binding(2) var<storage, read> patches: array<T>;  // [rows - 1, cols]
@group(0) @binding(3) var<storage, read> pos: array<T>;      // [rows, cols]
@group(0) @binding(4) var<storage, read_write> y: array<TY>; // [rows, cols]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let e = flat_group(wid, nwg) * 256u + lid;
    if (e >= p.rows * p.cols) {
        return;
    }
    var v = f32(pos[e]);
    if (e < p.cols) {
        v += f32(cls[e]);
    } else {
        v += f32(patches[e - p.cols]);
    }
    y[e] = TY(as_stored(v, HALF));
}
