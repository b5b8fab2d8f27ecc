//! A ViT's token rows from its patch embedding: the CLS token before the patch tokens,
//! plus the position embedding, written as the residual stream's dtype: what
//! `concat_rows`, an `Add` and a cast record as three dispatches, in one
//! (`shaders/tokens.wgsl`), with the same values: the sum rounded to the parts' dtype as
//! the add writes it, then converted.
//!
//! - `cls`: [1, C]; `patches`: [N, C]; `pos`: [1 + N, C]; one dtype (f16 or f32).
//! - Output: [1 + N, C] of `out`.

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::DType;

const SHADER: &str = include_str!("../../shaders/tokens.wgsl");

fn source(t: DType, out: DType) -> ShaderSource {
    ShaderSource::new("tokens", "main", &[SHADER])
        .alias("T", t.wgsl())
        .alias("TY", out.wgsl())
        .bool("HALF", t == DType::F16 && out == DType::F32)
}

/// Every variant [`tokens`] creates, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for t in [DType::F16, DType::F32] {
        for out in [DType::F16, DType::F32] {
            v.push(source(t, out));
        }
    }
    v
}

/// Records the token rows of `cls`, `patches` and `pos` (see the module doc).
pub fn tokens(
    pb: &mut PlanBuilder,
    cls: TensorId,
    patches: TensorId,
    pos: TensorId,
    out: DType,
) -> Result<TensorId> {
    let (sc, sp, se) = (pb.shape(cls), pb.shape(patches), pb.shape(pos));
    let t = pb.dtype(patches);
    let fits =
        matches!((sc, sp, se), ([1, c], [n, cp], [r, ce]) if c == cp && c == ce && *r == n + 1);
    if !fits || pb.dtype(cls) != t || pb.dtype(pos) != t {
        return Err(shape_err(
            "tokens",
            format!(
                "cls {sc:?}, patches {sp:?} and pos {se:?} must be [1, C], [N, C] and \
                 [1 + N, C] of one dtype"
            ),
        ));
    }
    let (rows, cols) = (se[0], se[1]);
    let label = format!("tokens({}, {})", pb.short(patches), pb.short(pos));
    let y = pb.temp(&label, &[rows, cols], out);
    let binds = vec![
        Bind::Params(vec![rows as u32, cols as u32]),
        Bind::Read(cls),
        Bind::Read(patches),
        Bind::Read(pos),
        Bind::Write(y),
    ];
    let groups = grid_1d(pb.ctx(), ((rows * cols) as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(t, out), binds, groups)?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::elementwise::{binary_ref, Binary};
    use crate::ops::layout::concat_rows_ref;
    use crate::testing::{gpu, seed, Rng};

    /// The kernel against the three ops it stands for: the reference concat and add, the
    /// sum rounded to f16 where the parts or the output are f16 (as the GPU's add and
    /// cast write it).
    fn check(n: usize, c: usize, t: DType, out: DType) {
        let mut rng = Rng::new(seed());
        let cls = rng.tensor(&[1, c], 1.0, t);
        let patches = rng.tensor(&[n, c], 1.0, t);
        let pos = rng.tensor(&[n + 1, c], 0.5, t);
        let mut pb = PlanBuilder::new(gpu());
        let ids = [("cls", &cls), ("patches", &patches), ("pos", &pos)]
            .map(|(name, v)| pb.input(name, &v.shape, t));
        let y = tokens(&mut pb, ids[0], ids[1], ids[2], out).unwrap();
        assert_eq!(pb.len(), 1);
        pb.keep(y);
        let plan = pb.finish().unwrap();
        for (id, v) in ids.iter().zip([&cls, &patches, &pos]) {
            plan.write(gpu(), *id, &v.data).unwrap();
        }
        plan.poison(gpu());
        plan.run(gpu()).unwrap();
        let got = plan.read(gpu(), y).unwrap();
        let sum = binary_ref(&concat_rows_ref(&[&cls, &patches]), &pos, Binary::Add);
        let what = format!("tokens [{n}+1, {c}] {t:?} -> {out:?}");
        assert_eq!(got.shape, [n + 1, c]);
        for (i, (&g, &s)) in got.data.iter().zip(&sum.data).enumerate() {
            // Rounded as the add writes the sum (t), then as the cast writes it (out).
            let want = match (t, out) {
                (DType::F32, DType::F32) => s,
                _ => half::f16::from_f32(s).to_f32(),
            };
            // The sums of two f16 or two f32 values are exact in f32, and f16's rounding
            // is to nearest even on either side, so every element is equal, but where
            // the sum is below f16's normal range: as_stored keeps 11 bits there, where
            // an f16 holds fewer, within its spacing of 2^-24.
            let tol = if t == DType::F16 && out == DType::F32 && s.abs() < 6.2e-5 {
                6e-8
            } else {
                0.0
            };
            assert!(
                (g - want).abs() <= tol,
                "{what}: element {i} is {g}, want {want}"
            );
        }
    }

    #[test]
    fn tokens_match_concat_then_add_then_cast() {
        // A width that is no multiple of 4 and 7 patches; EVA02's 1024 patches of 768.
        for t in [DType::F16, DType::F32] {
            for out in [DType::F16, DType::F32] {
                check(7, 13, t, out);
            }
        }
        check(1024, 768, DType::F16, DType::F32);
    }

    #[test]
    fn tokens_reject_parts_that_do_not_line_up() {
        let mut pb = PlanBuilder::new(gpu());
        let f16 = DType::F16;
        let cls = pb.input("cls", &[1, 8], f16);
        let patches = pb.input("patches", &[4, 8], f16);
        let short = pb.input("short", &[4, 8], f16);
        let pos32 = pb.input("pos32", &[5, 8], DType::F32);
        for pos in [short, pos32] {
            let e = tokens(&mut pb, cls, patches, pos, f16)
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("tokens:") && e.contains("[1 + N, C]"), "{e}");
        }
        assert_eq!(pb.len(), 0);
    }
}
