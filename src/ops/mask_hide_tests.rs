use super::*;
use crate::ops::gemm::Variant;
use crate::ops::layout::reshape;
use crate::ops::matmul::{matmul, Matmul};
use crate::ops::resize::resize_to;
use crate::testing::{assert_same_bits, gpu, run_plan_outputs, seed, Rng};

/// (Q, K, (H, W), (Ho, Wo)).
type Case = (usize, usize, (usize, usize), (usize, usize));

/// The decoder's shapes (2 queries, K = 256, 128 x 128 features, each level's size) and
/// odd ones: K, H and W not multiples of anything, up- as well as downsampling, a size
/// that is not a multiple of the workgroup, and 16 queries (the most).
const CASES: [Case; 7] = [
    (2, 256, (128, 128), (16, 16)),
    (2, 256, (128, 128), (32, 32)),
    (2, 256, (128, 128), (64, 64)),
    (3, 37, (29, 23), (11, 7)),
    (5, 19, (6, 5), (13, 17)),
    (16, 8, (9, 40), (9, 40)),
    (1, 1, (1, 1), (3, 2)),
];

/// Embedding and features as the decoder's: f32, unit normal (logits of rms sqrt(K)).
fn operands(rng: &mut Rng, q: usize, k: usize, (h, w): (usize, usize)) -> [HostTensor; 2] {
    [
        rng.tensor(&[q, k], 1.0, DType::F32),
        rng.tensor(&[k, h, w], 1.0, DType::F32),
    ]
}

/// The decoder's pair on the GPU beside the fused kernel: the f32 mask matmul on the core
/// the decoder picks for it, then `resize_to` with `then`.
#[test]
fn the_fused_kernel_gives_the_bits_of_the_matmul_then_the_resize() {
    let mut rng = Rng::new(seed());
    for (q, k, hw, size) in CASES {
        let [e, f] = operands(&mut rng, q, k, hw);
        for then in [None, Some(THEN)] {
            let mut pb = PlanBuilder::new(gpu());
            let ei = pb.input("embed", &e.shape, DType::F32);
            let fi = pb.input("features", &f.shape, DType::F32);
            let fused = record(&mut pb, ei, fi, size, then).unwrap();
            let flat = reshape(&mut pb, fi, &[k, hw.0 * hw.1]).unwrap();
            let opt = Matmul {
                variant: Variant::for_operands(gpu(), DType::F32, DType::F32).for_rows(q),
                ..Default::default()
            };
            let logits = matmul(&mut pb, ei, flat, &opt).unwrap();
            let logits = reshape(&mut pb, logits, &[q, hw.0, hw.1]).unwrap();
            let opt = ResizeOpt {
                then,
                ..Default::default()
            };
            let apart = resize_to(&mut pb, logits, size, Mode::Bilinear, DType::F32, opt).unwrap();
            let apart = reshape(&mut pb, apart, &[q, size.0 * size.1]).unwrap();
            pb.keep(fused);
            pb.keep(apart);
            let plan = pb.finish().unwrap();
            let got = run_plan_outputs(&plan, &[(ei, &e), (fi, &f)], [fused, apart]);
            let what = format!("{q}x{k} @ {hw:?} -> {size:?}, then {then:?}");
            // The same f32 operations in the same order: the sum over k, then the mixes.
            assert_same_bits(&what, &got[0], &got[1]);
        }
    }
}

#[test]
fn matches_the_reference_where_rounding_cannot_decide() {
    let mut rng = Rng::new(seed());
    for (q, k, hw, size) in CASES {
        let [e, f] = operands(&mut rng, q, k, hw);
        let mut pb = PlanBuilder::new(gpu());
        let ei = pb.input("embed", &e.shape, DType::F32);
        let fi = pb.input("features", &f.shape, DType::F32);
        let logits = record(&mut pb, ei, fi, size, None).unwrap();
        let hidden = mask_hide(&mut pb, ei, fi, size).unwrap();
        pb.keep(logits);
        pb.keep(hidden);
        let plan = pb.finish().unwrap();
        let got = run_plan_outputs(&plan, &[(ei, &e), (fi, &f)], [logits, hidden]);
        let want = resized_logits_ref(&e, &f, size).unwrap();
        let want_hidden = mask_hide_ref(&e, &f, size).unwrap();
        // Each tap is an f32 sum of K products, which the GPU may fuse and the reference
        // does not: its error is at most (K + 1) u sum_k |E F| (u = 2^-24), and the three
        // mixes add at most 3 u of the taps' magnitudes. A convex mix of the taps' bounds
        // bounds the mix, so the bound is (K + 4) u resize(|E| @ |F|), with 2x for the
        // weights' own rounding.
        let abs =
            |t: &HostTensor| HostTensor::new(&t.shape, t.data.iter().map(|v| v.abs()).collect());
        let scale = resized_logits_ref(&abs(&e), &abs(&f), size).unwrap();
        let u = f32::EPSILON / 2.0;
        for i in 0..want.data.len() {
            let bound = 2.0 * (k + 4) as f32 * u * scale.data[i];
            let (g, w) = (got[0].data[i], want.data[i]);
            assert!(
                (g - w).abs() <= bound,
                "{q}x{k} @ {hw:?} -> {size:?}: logit {i} is {g}, the reference {w} (bound {bound:e})"
            );
            // The threshold may differ only where the logit is within that bound of 0.
            if got[1].data[i] != want_hidden.data[i] {
                assert!(w.abs() <= bound, "{i}: hidden differs at logit {w}");
            }
            assert!(got[1].data[i] == 0.0 || got[1].data[i] == 1.0);
        }
        // Random logits hide about half the keys: the threshold was exercised both ways.
        let hidden_count = got[1].data.iter().filter(|&&v| v == 1.0).count();
        if want.data.len() >= 64 {
            assert!(hidden_count > 0 && hidden_count < want.data.len());
        }
    }
}

#[test]
fn bad_operands_are_refused() {
    let mut pb = PlanBuilder::new(gpu());
    let e = pb.input("e", &[17, 8], DType::F32);
    let f = pb.input("f", &[8, 4, 4], DType::F32);
    let e16 = pb.input("e16", &[2, 8], DType::F16);
    let f7 = pb.input("f7", &[7, 4, 4], DType::F32);
    let e2 = pb.input("e2", &[2, 8], DType::F32);
    for (a, b, size, why) in [
        (e, f, (2, 2), "17 queries"),
        (e16, f, (2, 2), "f16 embedding"),
        (e2, f7, (2, 2), "K differs"),
        (e2, f, (0, 2), "empty size"),
    ] {
        let err = mask_hide(&mut pb, a, b, size).unwrap_err().to_string();
        assert!(err.starts_with("mask_hide:"), "{why}: {err}");
    }
}
