//! EVA02's 2-D rotary position embedding, applied to a token range so that CLS is skipped.
//!
//! - `x`: [tokens, heads * head_dim] (q or k as the projection writes them).
//! - `cos`, `sin`: [count, head_dim] f32 tables from [`eva02_tables`]; tokens
//!   `start..start + count` are rotated, the others copied.

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/rope.wgsl");

fn source(t: DType) -> ShaderSource {
    ShaderSource::new("rope", "main", &[SHADER]).alias("T", t.wgsl())
}

/// Every variant [`rope`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![source(DType::F16), source(DType::F32)]
}

/// EVA02's cos and sin tables, each [grid * grid, head_dim], for patch token h * grid + w.
///
/// Per axis: `freqs = 1 / theta^(arange(0, head_dim/2, 2) / (head_dim/2))`, positions
/// `t = arange(grid) / grid * pt_seq_len`, every angle repeated twice (interleaved). The
/// row (h) angles fill dims `0..head_dim/2`, the column (w) angles the rest. `head_dim`
/// must be a multiple of 4 (pairs of angles per axis).
pub fn eva02_tables(
    grid: usize,
    head_dim: usize,
    pt_seq_len: f32,
    theta: f32,
) -> Result<(HostTensor, HostTensor)> {
    if !head_dim.is_multiple_of(4) || head_dim == 0 || grid == 0 {
        return Err(shape_err("rope", format!("EVA02 tables need head_dim a multiple of 4 (got {head_dim}) and a grid (got {grid})")));
    }
    let half = head_dim / 2;
    let freqs: Vec<f32> = (0..half / 2)
        .map(|i| 1.0 / theta.powf((2 * i) as f32 / half as f32))
        .collect();
    let pos = |i: usize| i as f32 / grid as f32 * pt_seq_len;
    let (mut c, mut s) = (Vec::new(), Vec::new());
    for h in 0..grid {
        for w in 0..grid {
            for d in 0..head_dim {
                let (axis_pos, f) = if d < half {
                    (pos(h), freqs[d / 2])
                } else {
                    (pos(w), freqs[(d - half) / 2])
                };
                let angle = axis_pos * f;
                c.push(angle.cos());
                s.push(angle.sin());
            }
        }
    }
    let shape = [grid * grid, head_dim];
    Ok((HostTensor::new(&shape, c), HostTensor::new(&shape, s)))
}

/// Records the rotation of tokens `start..start + count` of `x`.
pub fn rope(
    pb: &mut PlanBuilder,
    x: TensorId,
    cos: TensorId,
    sin: TensorId,
    heads: usize,
    start: usize,
) -> Result<TensorId> {
    let tokens = pb.shape(x).first().copied().unwrap_or(0);
    rope_periodic(pb, x, tokens, cos, sin, heads, start)
}

/// [`rope`] of tensors of one shape (q and k) with the same tables: one dispatch where
/// they are row views `stride` rows apart in one buffer ([`PlanBuilder::row_planes`],
/// as [`crate::ops::matmul::linear_planes`] writes them), else one each.
pub fn rope_many(
    pb: &mut PlanBuilder,
    xs: &[TensorId],
    cos: TensorId,
    sin: TensorId,
    heads: usize,
    start: usize,
) -> Result<Vec<TensorId>> {
    let label = format!(
        "planes({})",
        xs.iter()
            .map(|&x| pb.short(x))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let Some((span, stride)) = pb.row_planes(&label, xs) else {
        return xs
            .iter()
            .map(|&x| rope(pb, x, cos, sin, heads, start))
            .collect();
    };
    let y = rope_periodic(pb, span, stride, cos, sin, heads, start)?;
    let tokens = pb.shape(xs[0])[0];
    (0..xs.len())
        .map(|i| super::layout::slice_rows(pb, y, i * stride, tokens))
        .collect()
}

/// [`rope`] of `x` as planes of `period` rows: row r is token r % period.
fn rope_periodic(
    pb: &mut PlanBuilder,
    x: TensorId,
    period: usize,
    cos: TensorId,
    sin: TensorId,
    heads: usize,
    start: usize,
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    let sc = pb.shape(cos).to_vec();
    let ok = sx.len() == 2
        && sc.len() == 2
        && heads > 0
        && sc[1].is_multiple_of(2)
        && sx[1] == heads * sc[1]
        && start + sc[0] <= period.min(sx[0])
        && pb.shape(sin) == sc
        && pb.dtype(cos) == DType::F32
        && pb.dtype(sin) == DType::F32;
    if !ok {
        return Err(shape_err(
            "rope",
            format!(
                "x {sx:?} must be [tokens, {heads} heads * head_dim] and cos/sin {sc:?}, {:?} f32 [count, head_dim] (even head_dim) with start {start} + count <= tokens",
                pb.shape(sin)
            ),
        ));
    }
    let label = format!("rope({})", pb.short(x));
    let y = pb.temp(&label, &sx, pb.dtype(x));
    let params = [sx[0], heads, sc[1], start, sc[0], period]
        .iter()
        .map(|&v| v as u32)
        .collect();
    let binds = vec![
        Bind::Params(params),
        Bind::Read(x),
        Bind::Read(cos),
        Bind::Read(sin),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), ((sx[0] * sx[1]) as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(pb.dtype(x)), binds, groups)?;
    Ok(y)
}

/// CPU reference of [`rope`]: `x * cos + rotate_half(x) * sin` on the token range.
pub fn rope_ref(
    x: &HostTensor,
    cos: &HostTensor,
    sin: &HostTensor,
    heads: usize,
    start: usize,
) -> HostTensor {
    let (count, hd) = (cos.shape[0], cos.shape[1]);
    let width = heads * hd;
    let mut y = x.data.clone();
    for t in start..start + count {
        for h in 0..heads {
            let base = t * width + h * hd;
            for d in (0..hd).step_by(2) {
                let (x0, x1) = (x.data[base + d], x.data[base + d + 1]);
                let r = (t - start) * hd + d;
                y[base + d] = x0 * cos.data[r] - x1 * sin.data[r];
                y[base + d + 1] = x1 * cos.data[r + 1] + x0 * sin.data[r + 1];
            }
        }
    }
    HostTensor::new(&x.shape, y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    fn check(grid: usize, heads: usize, head_dim: usize, rng: &mut Rng) {
        let tokens = 1 + grid * grid; // CLS first
        let x = rng.tensor(&[tokens, heads * head_dim], 1.0, DType::F16);
        let (c, s) = eva02_tables(grid, head_dim, 16.0, 10000.0).unwrap();
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &x.shape, DType::F16);
        let (ci, si) = (
            pb.constant("cos", &c, DType::F32),
            pb.constant("sin", &s, DType::F32),
        );
        let y = rope(&mut pb, xi, ci, si, heads, 1).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        let want = rope_ref(&x, &c, &s, heads, 1);
        assert_eq!(
            &got.data[..heads * head_dim],
            &x.data[..heads * head_dim],
            "CLS must pass through unchanged"
        );
        // f16 output rounding of O(1) values.
        assert_close(
            &format!("rope grid {grid} {heads}x{head_dim}"),
            &got,
            &want,
            1e-3,
            4e-3,
        );
    }

    #[test]
    fn rotates_patch_tokens_and_skips_cls() {
        let mut rng = Rng::new(seed());
        check(32, 12, 64, &mut rng); // EVA02-B/16 at 512: 1025 tokens, 12 heads x 64
        check(5, 3, 12, &mut rng);
    }

    #[test]
    fn planes_of_one_buffer_rotate_in_one_dispatch() {
        // q and k as linear_planes leaves them: row views `stride` rows apart (padding
        // rows between); and two separate tensors, which take a dispatch each.
        let mut rng = Rng::new(seed());
        let (grid, heads, hd) = (5, 3, 12);
        let tokens = 1 + grid * grid;
        let width = heads * hd;
        let (c, s) = eva02_tables(grid, hd, 16.0, 10000.0).unwrap();
        let mut pb = PlanBuilder::new(gpu());
        let stride = pb.bindable_rows(tokens, width * DType::F16.size());
        let x = rng.tensor(&[2 * stride, width], 1.0, DType::F16);
        let xi = pb.input("x", &x.shape, DType::F16);
        let (ci, si) = (
            pb.constant("cos", &c, DType::F32),
            pb.constant("sin", &s, DType::F32),
        );
        let h = crate::ops::elementwise::unary(
            &mut pb,
            xi,
            crate::ops::elementwise::Unary::Scale(1.0),
            DType::F16,
        )
        .unwrap();
        let parts: Vec<TensorId> = [0, stride]
            .iter()
            .map(|&r| pb.view_rows("part", h, r, tokens).expect("aligned planes"))
            .collect();
        let before = pb.len();
        let ys = rope_many(&mut pb, &parts, ci, si, heads, 1).unwrap();
        assert_eq!(pb.len(), before + 1, "one dispatch for both planes");
        let (a, b) = (
            pb.input("a", &[tokens, width], DType::F16),
            pb.input("b", &[tokens, width], DType::F16),
        );
        let before = pb.len();
        let zs = rope_many(&mut pb, &[a, b], ci, si, heads, 1).unwrap();
        assert_eq!(pb.len(), before + 2, "separate tensors: one dispatch each");
        ys.iter().chain(&zs).for_each(|&y| pb.keep(y));
        let plan = pb.finish().unwrap();
        let part = |r: usize| {
            HostTensor::new(
                &[tokens, width],
                x.data[r * width..(r + tokens) * width].to_vec(),
            )
        };
        let inputs = [part(0), part(stride)];
        for (id, t) in [(xi, &x), (a, &inputs[0]), (b, &inputs[1])] {
            plan.write(gpu(), id, &t.data).unwrap();
        }
        plan.poison(gpu());
        plan.run(gpu()).unwrap();
        for (i, want_in) in inputs.iter().enumerate() {
            let want = rope_ref(want_in, &c, &s, heads, 1);
            for (what, id) in [("planes", ys[i]), ("separate", zs[i])] {
                let got = plan.read(gpu(), id).unwrap();
                // f16 output rounding of O(1) values, as above.
                assert_close(&format!("{what} {i}"), &got, &want, 1e-3, 4e-3);
            }
        }
    }

    #[test]
    fn tables_follow_eva02_layout() {
        // Token (h=1, w=0): dims 0..32 carry h's angles, dims 32..64 w's (zero).
        let (c, s) = eva02_tables(32, 64, 16.0, 10000.0).unwrap();
        let row = 32; // h = 1, w = 0
        let t = 1.0 / 32.0 * 16.0;
        for i in 0..16 {
            let f = 1.0 / 10000f32.powf(2.0 * i as f32 / 32.0);
            for r in 0..2 {
                assert!((s.data[row * 64 + 2 * i + r] - (t * f).sin()).abs() < 1e-6);
                assert_eq!(s.data[row * 64 + 32 + 2 * i + r], 0.0);
                assert_eq!(c.data[row * 64 + 32 + 2 * i + r], 1.0);
            }
        }
    }

    #[test]
    fn table_longer_than_tokens_is_an_error() {
        let (c, s) = eva02_tables(4, 8, 16.0, 10000.0).unwrap();
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[10, 16], DType::F16);
        let (ci, si) = (
            pb.constant("cos", &c, DType::F32),
            pb.constant("sin", &s, DType::F32),
        );
        let e = rope(&mut pb, x, ci, si, 2, 1).unwrap_err().to_string();
        assert!(
            e.starts_with("rope:") && e.contains("[10, 16]") && e.contains("[16, 8]"),
            "{e}"
        );
    }
}
