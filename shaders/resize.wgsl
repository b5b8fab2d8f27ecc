// Resize of a [C, H, W] map to [C, Ho, Wo], PyTorch's F.interpolate semantics:
// - bilinear, align_corners=False: src = max((dst + 0.5) * in/out - 0.5, 0), clamped taps;
// - nearest: src = min(floor(dst * in/out), in - 1).
// Then common.wgsl's unary op THEN on each output (OP_CAST: none), with `scale`.
// The bilinear taps come from resize_taps.wgsl, which follows this file.
// One invocation per output element (resize_quad.wgsl: four). Defines: BILINEAR,
// TOKENS: bool; THEN: u32; T (x), TY (y). With TOKENS, y is written [Ho * Wo, C] (a token
// per pixel) instead.

struct Params {
    c: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
    scale: f32,  // THEN's factor (OP_SCALE)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<T>;         // [C, H, W]
@group(0) @binding(2) var<storage, read_write> y: array<TY>;  // [C, Ho, Wo] or [Ho * Wo, C]

fn nearest(dst: u32, n_in: u32, n_out: u32) -> u32 {
    let scale = f32(n_in) / f32(n_out);
    return min(u32(floor(f32(dst) * scale)), n_in - 1u);
}

// (channel, output x, output y) of element i of y in its own layout.
fn coords(i: u32) -> vec3<u32> {
    var ch = i / (p.wo * p.ho);
    var px = i % (p.wo * p.ho);
    if (TOKENS) {
        ch = i % p.c;
        px = i / p.c;
    }
    return vec3<u32>(ch, px % p.wo, px / p.wo);
}

// The output at channel ch, pixel (ox, oy), THEN applied.
fn value(ch: u32, ox: u32, oy: u32) -> f32 {
    let base = ch * p.h * p.w;
    var v: f32;
    if (BILINEAR) {
        let ty = taps(oy, p.h, p.ho);
        let tx = taps(ox, p.w, p.wo);
        let r0 = base + u32(ty.x) * p.w;
        let r1 = base + u32(ty.y) * p.w;
        let top = mix(f32(x[r0 + u32(tx.x)]), f32(x[r0 + u32(tx.y)]), tx.z);
        let bottom = mix(f32(x[r1 + u32(tx.x)]), f32(x[r1 + u32(tx.y)]), tx.z);
        v = mix(top, bottom, ty.z);
    } else {
        v = f32(x[base + nearest(oy, p.h, p.ho) * p.w + nearest(ox, p.w, p.wo)]);
    }
    return unary_op(v, THEN, p.scale);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.c * p.ho * p.wo) {
        return;
    }
    let at = coords(i);
    y[i] = TY(value(at.x, at.y, at.z));
}
