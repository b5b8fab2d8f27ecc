// matmul_norm.wgsl's statistics from A's row itself: two passes over its K elements in
// f32, as the CPU reference.

// Sum over row m of (A - shift), squared where `square`.
fn row_sum(batch: u32, m: u32, shift: f32, square: bool) -> f32 {
    var s = 0.0;
    if (VEC_A) {
        var s4 = vec4<f32>();
        for (var k = 0u; k < p.k; k += 4u) {
            let d = raw_a4(batch, m, k) - vec4<f32>(shift);
            s4 += select(d, d * d, square);
        }
        s = s4.x + s4.y + s4.z + s4.w;
    } else {
        for (var k = 0u; k < p.k; k++) {
            let d = raw_a(batch, m, k) - shift;
            s += select(d, d * d, square);
        }
    }
    return s;
}

fn row_moments(batch: u32, m: u32) -> vec2<f32> {
    let mean = row_sum(batch, m, 0.0, false) / f32(p.k);
    return vec2<f32>(mean, row_sum(batch, m, mean, true) / f32(p.k));
}
