// Mask2Former's semantic map: out[c, p] = sum_q softmax(cls[q, :])[c] * sigmoid(mask[q, p])
// for the first `classes` columns of cls (the last one, "no object", is dropped). f32 math.
// Defines: T (cls and mask type). One invocation per pixel.

const MAX_QUERIES: u32 = 16u;
const MAX_CLASSES: u32 = 16u;

struct Params {
    queries: u32,
    classes: u32,  // cls has classes + 1 columns
    pixels: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cls: array<T>;        // [queries, classes + 1]
@group(0) @binding(2) var<storage, read> mask: array<T>;       // [queries, pixels]
@group(0) @binding(3) var<storage, read_write> out: array<f32>; // [classes, pixels]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let px = flat_group(wid, nwg) * 256u + lid;
    if (px >= p.pixels) {
        return;
    }
    var acc: array<f32, MAX_CLASSES>;
    let cols = p.classes + 1u;
    for (var q = 0u; q < p.queries; q++) {
        var mx = -3.4e38;
        for (var c = 0u; c < cols; c++) {
            mx = max(mx, f32(cls[q * cols + c]));
        }
        var den = 0.0;
        for (var c = 0u; c < cols; c++) {
            den += exp(f32(cls[q * cols + c]) - mx);
        }
        let m = sigmoid(f32(mask[q * p.pixels + px]));
        for (var c = 0u; c < p.classes; c++) {
            acc[c] += exp(f32(cls[q * cols + c]) - mx) / den * m;
        }
    }
    for (var c = 0u; c < p.classes; c++) {
        out[c * p.pixels + px] = acc[c];
    }
}
