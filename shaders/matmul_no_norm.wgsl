// matmul's A read as it is (see matmul_norm.wgsl).
fn begin_rows(batch: u32, m0: u32, rows: u32, t: u32, wg: u32) {}

fn normed(m: u32, k: u32, v: f32) -> f32 {
    return v;
}

fn normed4(m: u32, k: u32, v: vec4<f32>) -> vec4<f32> {
    return v;
}
