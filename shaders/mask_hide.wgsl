// The keys a Mask2Former layer hides at the next level, straight from the mask embedding
// E [Q, K] and the mask features F [K, H * W]: out[q, oy, ox] = THEN(L'[q, oy, ox]), with
// L = E @ F the mask logits [Q, H, W] and L' their bilinear resize to [Ho, Wo]
// (THEN: common.wgsl's unary op, SigmoidBelowHalf: 1 where sigmoid < 0.5, else 0; the
// tests also take none, to compare the logits).
// Only the four taps of each output are computed (resize_taps.wgsl, as resize.wgsl takes
// them), each as gemm.wgsl's plain core computes an element of L: acc += E[q, k] * F[k, tap]
// in f32, k in order; then mixed as resize.wgsl mixes them. So each output is what the
// matmul and the resize give, and L never goes to memory.
// f32 operands and math. One invocation per output pixel, for every query; F is read once
// per tap. Defines: THEN, MAX_QUERIES: u32.

struct Params {
    queries: u32,  // <= MAX_QUERIES
    k: u32,
    h: u32,
    w: u32,
    ho: u32,
    wo: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> e: array<f32>;          // [Q, K]
@group(0) @binding(2) var<storage, read> f: array<f32>;          // [K, H * W]
@group(0) @binding(3) var<storage, read_write> out: array<f32>;  // [Q, Ho * Wo]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let px = flat_group(wid, nwg) * 256u + lid;
    let pixels = p.ho * p.wo;
    if (px >= pixels) {
        return;
    }
    let ty = taps(px / p.wo, p.h, p.ho);
    let tx = taps(px % p.wo, p.w, p.wo);
    let r0 = u32(ty.x) * p.w;
    let r1 = u32(ty.y) * p.w;
    // The taps (top left, top right, bottom left, bottom right) in F's columns.
    let at = vec4<u32>(r0 + u32(tx.x), r0 + u32(tx.y), r1 + u32(tx.x), r1 + u32(tx.y));
    let hw = p.h * p.w;
    var acc: array<vec4<f32>, MAX_QUERIES>;  // [q] the four taps' logits
    for (var k = 0u; k < p.k; k++) {
        let row = k * hw;
        let fk = vec4<f32>(f[row + at.x], f[row + at.y], f[row + at.z], f[row + at.w]);
        for (var q = 0u; q < p.queries; q++) {
            acc[q] += e[q * p.k + k] * fk;
        }
    }
    for (var q = 0u; q < p.queries; q++) {
        let l = acc[q];
        let top = mix(l.x, l.y, tx.z);
        let bottom = mix(l.z, l.w, tx.z);
        out[q * pixels + px] = unary_op(mix(top, bottom, ty.z), THEN, 1.0);
    }
}
