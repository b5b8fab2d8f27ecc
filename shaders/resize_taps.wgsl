// Bilinear taps with align_corners=False, as F.interpolate takes them: the source
// coordinate max((dst + 0.5) * in/out - 0.5, 0), its two clamped neighbours, and the
// weight of the second. Shared by resize.wgsl and mask_hide.wgsl, so that both mix the
// same taps with the same weights.

// (first tap, second tap, weight of the second) along one axis, the taps as f32.
fn taps(dst: u32, n_in: u32, n_out: u32) -> vec3<f32> {
    let scale = f32(n_in) / f32(n_out);
    let src = max((f32(dst) + 0.5) * scale - 0.5, 0.0);
    let i0 = min(u32(floor(src)), n_in - 1u);
    let i1 = min(i0 + 1u, n_in - 1u);
    return vec3<f32>(f32(i0), f32(i1), src - f32(i0));
}
