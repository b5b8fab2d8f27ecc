//! The semantic map of a Mask2Former head from its class and mask predictions:
//! `einsum('qc,qhw->chw', softmax(cls)[:, :C], sigmoid(mask))`.
//!
//! - `cls`: [Q, C + 1] logits, the last column "no object". `mask`: [Q, H, W] logits.
//! - Output: [C, H, W] f32. The channels need not sum to 1.

use super::activation::sigmoid;
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/seg_map.wgsl");

/// Most queries and classes the kernel holds.
pub const MAX_QUERIES: usize = 16;
pub const MAX_CLASSES: usize = 16;

fn source(t: DType) -> ShaderSource {
    ShaderSource::new("seg_map", "main", &[SHADER]).alias("T", t.wgsl())
}

/// Both variants, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![source(DType::F16), source(DType::F32)]
}

fn check(sc: &[usize], sm: &[usize]) -> Result<(usize, usize, usize)> {
    let ok = sc.len() == 2
        && sm.len() == 3
        && sc[0] == sm[0]
        && (1..=MAX_QUERIES).contains(&sc[0])
        && (2..=MAX_CLASSES + 1).contains(&sc[1])
        && sm[1] * sm[2] > 0;
    if !ok {
        return Err(shape_err(
            "seg_map",
            format!(
                "cls {sc:?} and mask {sm:?} must be [Q, C + 1] and [Q, H, W], \
                 Q <= {MAX_QUERIES}, 1 <= C <= {MAX_CLASSES}"
            ),
        ));
    }
    Ok((sc[0], sc[1] - 1, sm[1] * sm[2]))
}

/// Records the semantic map; see the module doc.
pub fn seg_map(pb: &mut PlanBuilder, cls: TensorId, mask: TensorId) -> Result<TensorId> {
    let sm = pb.shape(mask).to_vec();
    let (q, c, n) = check(pb.shape(cls), &sm)?;
    if pb.dtype(cls) != pb.dtype(mask) {
        return Err(shape_err("seg_map", "cls and mask must share a dtype"));
    }
    let label = format!("seg_map({})", pb.short(mask));
    let out = pb.temp(&label, &[c, sm[1], sm[2]], DType::F32);
    let binds = vec![
        Bind::Params(vec![q as u32, c as u32, n as u32]),
        Bind::Read(cls),
        Bind::Read(mask),
        Bind::Write(out),
    ];
    let groups = grid_1d(pb.ctx(), (n as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(pb.dtype(cls)), binds, groups)?;
    Ok(out)
}

/// CPU reference of [`seg_map`].
pub fn seg_map_ref(cls: &HostTensor, mask: &HostTensor) -> Result<HostTensor> {
    let (q, c, n) = check(&cls.shape, &mask.shape)?;
    let mut out = vec![0f32; c * n];
    for (row, m) in cls.data.chunks(c + 1).zip(mask.data.chunks(n)) {
        let mx = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let den: f32 = row.iter().map(|v| (v - mx).exp()).sum();
        for (k, o) in out.chunks_mut(n).enumerate() {
            let w = (row[k] - mx).exp() / den;
            for (o, &m) in o.iter_mut().zip(m) {
                *o += w * sigmoid(m);
            }
        }
    }
    debug_assert_eq!(cls.data.len(), q * (c + 1));
    Ok(HostTensor::new(&[c, mask.shape[1], mask.shape[2]], out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    #[test]
    fn matches_reference_at_the_heads_shapes() {
        let mut rng = Rng::new(seed());
        // The real head: 2 queries, 2 classes + no-object, 128x128; and an odd one.
        for (q, c, h, w) in [(2, 2, 128, 128), (5, 3, 7, 37)] {
            let cls = rng.tensor(&[q, c + 1], 2.0, DType::F16);
            let mask = rng.tensor(&[q, h, w], 4.0, DType::F16);
            let mut pb = PlanBuilder::new(gpu());
            let (ci, mi) = (
                pb.input("cls", &cls.shape, DType::F16),
                pb.input("mask", &mask.shape, DType::F16),
            );
            let out = seg_map(&mut pb, ci, mi).unwrap();
            pb.keep(out);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(ci, &cls), (mi, &mask)], out);
            let want = seg_map_ref(&cls, &mask).unwrap();
            // f32 math on the same f16 inputs; the GPU exp differs by a few ulp.
            assert_close(&format!("seg_map {q}x{c}x{h}x{w}"), &got, &want, 1e-5, 1e-5);
        }
    }

    #[test]
    fn one_query_with_certain_class_gives_its_sigmoid() {
        let cls = HostTensor::new(&[1, 3], vec![0.0, 100.0, 0.0]);
        let mask = HostTensor::new(&[1, 1, 2], vec![0.0, 2.0]);
        let out = seg_map_ref(&cls, &mask).unwrap();
        assert!(out.data[0].abs() < 1e-6 && out.data[1].abs() < 1e-6);
        assert!((out.data[2] - 0.5).abs() < 1e-6);
        assert!((out.data[3] - 1.0 / (1.0 + (-2f32).exp())).abs() < 1e-6);
    }

    #[test]
    fn bad_shapes_are_errors() {
        let e = seg_map_ref(
            &HostTensor::new(&[2, 3], vec![0.0; 6]),
            &HostTensor::new(&[3, 1, 1], vec![0.0; 3]),
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("seg_map:"), "{e}");
    }
}
