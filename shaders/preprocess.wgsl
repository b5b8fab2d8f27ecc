// The network's inputs from a camera frame, f32 math, output f16 [3, S, S].
// rgb:    x [H0, W0, 3] with 0..255 values (RGB order). Bilinear with half-pixel centres
//         and edge clamping (OpenCV INTER_LINEAR on uint8), rounded to a whole grey level
//         and clamped to 0..255 as the uint8 result is, then (v - mean[c]) / std[c].
// normal: nearest, src = floor(dst * H0 / S) (OpenCV INTER_NEAREST), then times `scale`.
//         HWC_SWAP: x is a [H0, W0, 3] PNG, tensor channel c = PNG channel 2 - c (OpenCV's
//         BGR load) and scale = 1 / 65535; else x is already [3, H0, W0] (D2NT's output).
// Defines: HWC_SWAP (bool), TX (input type).

struct Params {
    h0: u32,
    w0: u32,
    s: u32,
    scale: f32,
    mean: vec4<f32>,
    inv_std: vec4<f32>,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<TX>;
@group(0) @binding(2) var<storage, read_write> y: array<f16>;   // [3, s, s]

fn src_coord(d: u32, n_in: u32) -> vec2<f32> {
    // returns (index of the first tap, weight of the second)
    let f = max((f32(d) + 0.5) * f32(n_in) / f32(p.s) - 0.5, 0.0);
    let i = floor(f);
    return vec2<f32>(i, f - i);
}

fn px(row: u32, col: u32, c: u32) -> f32 {
    return f32(x[(row * p.w0 + col) * 3u + c]);
}

@compute @workgroup_size(256)
fn rgb(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let ss = p.s * p.s;
    if (i >= 3u * ss) {
        return;
    }
    let c = i / ss;
    let dy = (i % ss) / p.s;
    let dx = i % p.s;
    let sy = src_coord(dy, p.h0);
    let sx = src_coord(dx, p.w0);
    let y0 = u32(sy.x);
    let x0 = u32(sx.x);
    let y1 = min(y0 + 1u, p.h0 - 1u);
    let x1 = min(x0 + 1u, p.w0 - 1u);
    let top = px(y0, x0, c) * (1.0 - sx.y) + px(y0, x1, c) * sx.y;
    let bottom = px(y1, x0, c) * (1.0 - sx.y) + px(y1, x1, c) * sx.y;
    let v = clamp(floor(top * (1.0 - sy.y) + bottom * sy.y + 0.5), 0.0, 255.0);
    y[i] = f16((v - p.mean[c]) * p.inv_std[c]);
}

@compute @workgroup_size(256)
fn normal(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    let ss = p.s * p.s;
    if (i >= 3u * ss) {
        return;
    }
    let c = i / ss;
    let sy = ((i % ss) / p.s) * p.h0 / p.s;
    let sx = (i % p.s) * p.w0 / p.s;
    var v: f32;
    if (HWC_SWAP) {
        v = f32(x[(sy * p.w0 + sx) * 3u + 2u - c]);
    } else {
        v = f32(x[(c * p.h0 + sy) * p.w0 + sx]);
    }
    y[i] = f16(v * p.scale);
}
