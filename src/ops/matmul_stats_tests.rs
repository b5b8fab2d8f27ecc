//! Matmul's partial row statistics ([`matmul_with_stats`]) and a row norm read from them
//! ([`RowNorm::partials`]), against the references.

use super::tests::REL;
use super::*;
use crate::ops::layer_norm::layer_norm_ref;
use crate::testing::{
    assert_close, fast_gemm_variants, gpu, norm_weights, seed, tile_stats, tiled_gemm_variants, Rng,
};

/// A residual Linear of x [batch?, M, K] (dtype `ta`) writing f32 rows [.., N] and their
/// partials on tiled core `v`, then, on core `v2`, the LayerNorm of those rows from the
/// partials into `planes` Linear layers to N2 (one [`linear_planes`] where the batch is
/// 1, else a batched [`matmul`]). Checks the first output, the partials against the
/// rows it wrote, and the second against the reference norm then matmul of those rows.
fn check_chain(
    (v, v2): (Variant, Variant),
    (batch, m, k, n, n2): (usize, usize, usize, usize, usize),
    ta: DType,
) {
    let mut rng = Rng::new(seed());
    let lead = if batch == 1 { vec![] } else { vec![batch] };
    let shape = |last: usize| [&lead[..], &[m, last]].concat();
    let x = rng.tensor(&shape(k), 1.0, ta);
    let w = rng.tensor(&[n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[n], 0.5, DType::F16);
    // A stream off zero mean (an offset of 3), so that the means matter.
    let res = rng.tensor(&shape(n), 2.0, DType::F32);
    let res = HostTensor::new(&res.shape, res.data.iter().map(|v| v + 3.0).collect());
    let (gamma, beta) = norm_weights(&mut rng, n);
    let planes = if batch == 1 { 2 } else { 1 };
    let w2 = rng.tensor(&[planes, n2, n], 1.0 / (n as f32).sqrt(), DType::F16);
    let eps = 1e-6;

    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &shape(k), ta);
    let ri = pb.input("res", &shape(n), DType::F32);
    let opt = Matmul {
        trans_b: true,
        epilogue: Epilogue {
            bias: Some(pb.constant("bias", &bias, DType::F16)),
            act: Activation::None,
            residual: Some(ri),
        },
        out: Some(DType::F32),
        variant: v,
        ..Default::default()
    };
    let wi = pb.constant("w", &w, DType::F16);
    let (y, stats) = matmul_with_stats(&mut pb, xi, wi, &opt).unwrap();
    let prologue = Prologue::Norm(RowNorm {
        gamma: pb.constant("gamma", &gamma, DType::F16),
        beta: pb.constant("beta", &beta, DType::F16),
        eps,
        gate: None,
        partials: Some(stats),
    });
    let w2i = pb.constant("w2", &w2, DType::F16);
    let outs = if batch == 1 {
        linear_planes(&mut pb, y, prologue, w2i, None, DType::F32, v2, None).unwrap()
    } else {
        let w2i = pb.view("w2 [n2, n]", w2i, &[n2, n]);
        let opt = Matmul {
            trans_b: true,
            out: Some(DType::F32),
            variant: v2,
            prologue,
            ..Default::default()
        };
        vec![matmul(&mut pb, y, w2i, &opt).unwrap()]
    };
    assert_eq!(pb.len(), 2, "no dispatch between the GEMMs");
    for t in [y, stats].iter().chain(&outs) {
        pb.keep(*t);
    }
    let plan = pb.finish().unwrap();
    plan.write(gpu(), xi, &x.data).unwrap();
    plan.write(gpu(), ri, &res.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();

    let what = format!("{v:?} -> {v2:?}, [{batch}, {m}, {k}] {ta:?} to {n} to {planes} x {n2}");
    // f32 rows: only the order of the f32 dot products differs from the reference, about
    // 1e-6 relative; the reference sums in f32 too.
    let got_y = plan.read(gpu(), y).unwrap();
    let want_y = matmul_ref(&x, &w, true, Some(&bias), Activation::None, Some(&res));
    assert_close(&format!("{what}: rows"), &got_y, &want_y, 1e-5, 1e-4);
    // The partials of the rows as written: f32 sums of at most 64 terms in another order
    // than the f64 reference's, a few 1e-7 relative of the rows' magnitude (about 3, so
    // M2 of 64 squares about 64 x 4).
    let got_s = plan.read(gpu(), stats).unwrap();
    assert_close(
        &format!("{what}: partials"),
        &got_s,
        &tile_stats(&got_y),
        1e-5,
        1e-3,
    );
    // The norm of those rows, then the layers: f32 throughout on the plain and tiled
    // cores (1e-5, as check_normed's); the coop core rounds the normalised rows to f16 as
    // it stages them (REL, as every f16 matmul here).
    let h = layer_norm_ref(&got_y, &gamma, &beta, eps);
    for (p, &o) in outs.iter().enumerate() {
        let wp = HostTensor::new(&[n2, n], w2.data[p * n2 * n..][..n2 * n].to_vec());
        let want = matmul_ref(&h, &wp, true, None, Activation::None, None);
        let (rel, abs) = match v2 {
            Variant::Coop(_) => (REL, 2e-2),
            _ => (1e-5, 1e-4),
        };
        assert_close(
            &format!("{what}: plane {p}"),
            &plan.read(gpu(), o).unwrap(),
            &want,
            rel,
            abs,
        );
    }
}

#[test]
fn row_partials_and_a_norm_from_them_match_the_references_at_odd_shapes() {
    // 70 rows (two row blocks, the second part empty), N = 130: three tiles, the last of
    // 2 columns; K = 37 read singly and 36 four at a time; a batch of two into a batched
    // matmul, and one into two stacked planes (A shared, batch stride 0); every core
    // reads the norm, and the tiled and coop cores write it (coop from f16 operands).
    for v in fast_gemm_variants() {
        for v2 in std::iter::once(Variant::Plain).chain(fast_gemm_variants()) {
            for ta in [DType::F16, DType::F32] {
                if matches!(v, Variant::Coop(_)) && ta == DType::F32 {
                    continue; // f32 operands take the tiled core
                }
                check_chain((v, v2), (1, 70, 37, 130, 33), ta);
                check_chain((v, v2), (2, 19, 36, 68, 40), ta);
            }
        }
    }
}

#[test]
fn row_partials_at_eva02_size_match_the_references() {
    // EVA02's attention projection (768 to 768, onto the f32 stream) into its q, k, v
    // planes' shape (two here), f32 activations as the plain path runs them, and f16 on
    // the cooperative core as the cooperative path does.
    for v in tiled_gemm_variants() {
        check_chain((v, v), (1, 1025, 768, 768, 768), DType::F32);
    }
    if let Some(c) = gpu().coop {
        let v = Variant::Coop(c);
        check_chain((v, v), (1, 1025, 768, 768, 768), DType::F16);
    }
}

#[test]
fn row_statistics_are_refused_where_they_cannot_run() {
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[4, 8], DType::F32);
    let w = pb.input("w", &[8, 8], DType::F16);
    let g = pb.input("g", &[8], DType::F16);
    let wrong = pb.input("wrong", &[4, 2, 2], DType::F32);
    let right = pb.input("right", &[4, 1, 2], DType::F32);
    let gate = pb.input("gate", &[4, 8], DType::F32);
    let plain = Matmul {
        trans_b: true,
        variant: Variant::Plain,
        ..Default::default()
    };
    let e = matmul_with_stats(&mut pb, a, w, &plain)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("row statistics need a tiled or cooperative core"),
        "{e}"
    );
    for (partials, gate) in [(wrong, None), (right, Some(gate))] {
        let opt = Matmul {
            prologue: Prologue::Norm(RowNorm {
                gamma: g,
                beta: g,
                eps: 1e-6,
                gate,
                partials: Some(partials),
            }),
            ..plain
        };
        let e = matmul(&mut pb, a, w, &opt).unwrap_err().to_string();
        assert!(e.contains("norm partials"), "{e}");
    }
    assert_eq!(pb.len(), 0);
}
