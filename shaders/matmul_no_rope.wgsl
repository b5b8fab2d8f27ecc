// matmul's epilogue without a rotation (see matmul_rope.wgsl).
fn rotated(batch: u32, m: u32, n: u32, v: f32, pair: f32) -> f32 {
    return v;
}
