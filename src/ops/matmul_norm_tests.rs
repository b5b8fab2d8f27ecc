//! Matmul's row norms against the CPU reference: a LayerNorm of A's rows in the prologue
//! ([`Prologue::Norm`]) and of the output's rows after the epilogue ([`OutNorm`]).

use super::tests::REL;
use super::*;
use crate::ops::activation::silu;
use crate::ops::layer_norm::layer_norm_ref;
use crate::ops::rope::{eva02_tables, rope_ref};
use crate::testing::{assert_close, fast_gemm_variants, gpu, norm_weights, seed, Rng};

/// What [`check_normed`] runs after the norm: `planes` layers through [`linear_planes`]
/// (the first two rotated where `rope` gives the heads), or one layer through [`matmul`]
/// with a bias, GELU and a residual, on a batch of 2.
#[derive(Clone, Copy, Debug)]
enum AfterNorm {
    Planes { planes: usize, rope: Option<usize> },
    Single,
}

/// A row norm in the GEMM's prologue ([`Prologue::Norm`]) against the reference: the
/// reference norm of `x` [M, K] (or of `silu(x) * gate` where `gated`), x of dtype `ta`,
/// then the reference matmul (and rotation); outputs of `ta`.
fn check_normed(
    v: Variant,
    (m, k, n): (usize, usize, usize),
    ta: DType,
    gated: bool,
    after: AfterNorm,
) {
    let mut rng = Rng::new(seed());
    let batch = if matches!(after, AfterNorm::Single) {
        2
    } else {
        1
    };
    let xs = if batch == 1 {
        vec![m, k]
    } else {
        vec![batch, m, k]
    };
    // `t + by`, rounded to `dtype`.
    let shifted = |t: HostTensor, by: f32, dtype: DType| {
        let v: Vec<f32> = t.data.iter().map(|x| x + by).collect();
        HostTensor::new(&t.shape, dtype.round(&v))
    };
    // Rows off zero mean (an offset of 3), so that the mean matters.
    let x = shifted(rng.tensor(&xs, 2.0, DType::F32), 3.0, ta);
    let gate = gated.then(|| rng.tensor(&xs, 1.0, ta));
    let gamma = shifted(rng.tensor(&[k], 0.2, DType::F32), 1.0, DType::F16);
    let beta = rng.tensor(&[k], 0.2, DType::F16);
    let planes = match after {
        AfterNorm::Planes { planes, .. } => planes,
        AfterNorm::Single => 1,
    };
    let w = rng.tensor(&[planes, n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[planes, n], 0.5, DType::F16);
    let mut ys = xs.clone();
    *ys.last_mut().unwrap() = n;
    let res = rng.tensor(&ys, 1.0, ta);
    let eps = 1e-6;

    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &xs, ta);
    let gi = gate.as_ref().map(|_| pb.input("gate", &xs, ta));
    let (gmi, bti) = (
        pb.constant("gamma", &gamma, DType::F16),
        pb.constant("beta", &beta, DType::F16),
    );
    let prologue = Prologue::Norm(RowNorm {
        gamma: gmi,
        beta: bti,
        eps,
        gate: gi,
        partials: None,
    });
    let wi = pb.constant("w", &w, DType::F16);
    let ri = matches!(after, AfterNorm::Single).then(|| pb.input("res", &ys, ta));
    // Rotated runs are CLS and 5 x 5 tokens.
    let tables = match after {
        AfterNorm::Planes { rope: Some(h), .. } => Some(eva02_tables(5, n / h, 16.0, 1e4).unwrap()),
        _ => None,
    };
    let outs = match after {
        AfterNorm::Planes { rope, .. } => {
            let bi = pb.constant("bias", &bias, DType::F16);
            let plane_rope = rope
                .zip(tables.as_ref())
                .map(|(heads, (cos, sin))| PlaneRope {
                    cos: pb.constant("cos", cos, DType::F32),
                    sin: pb.constant("sin", sin, DType::F32),
                    planes: 2,
                    start: 1,
                    heads,
                });
            linear_planes(&mut pb, xi, prologue, wi, Some(bi), ta, v, plane_rope).unwrap()
        }
        AfterNorm::Single => {
            let w2 = pb.constant("w2", &HostTensor::new(&[n, k], w.data.clone()), DType::F16);
            let b1 = HostTensor::new(&[n], bias.data.clone());
            let epilogue = Epilogue {
                bias: Some(pb.constant("b1", &b1, DType::F16)),
                act: Activation::Gelu,
                residual: ri,
            };
            let opt = Matmul {
                trans_b: true,
                epilogue,
                out: Some(ta),
                variant: v,
                prologue,
                out_norm: None,
            };
            vec![matmul(&mut pb, xi, w2, &opt).unwrap()]
        }
    };
    assert_eq!(pb.len(), 1, "the norm is in the GEMM's dispatch");
    outs.iter().for_each(|&o| pb.keep(o));
    let plan = pb.finish().unwrap();
    plan.write(gpu(), xi, &x.data).unwrap();
    if let (Some(gi), Some(g)) = (gi, &gate) {
        plan.write(gpu(), gi, &g.data).unwrap();
    }
    if let Some(ri) = ri {
        plan.write(gpu(), ri, &res.data).unwrap();
    }
    plan.poison(gpu());
    plan.run(gpu()).unwrap();

    let normed_in = match &gate {
        Some(g) => HostTensor::new(
            &xs,
            x.data
                .iter()
                .zip(&g.data)
                .map(|(a, b)| silu(*a) * b)
                .collect(),
        ),
        None => x.clone(),
    };
    let h = layer_norm_ref(&normed_in, &gamma, &beta, eps);
    for (p, &o) in outs.iter().enumerate() {
        let wp = HostTensor::new(&[n, k], w.data[p * n * k..][..n * k].to_vec());
        let bp = HostTensor::new(&[n], bias.data[p * n..][..n].to_vec());
        let mut want = match after {
            AfterNorm::Single => matmul_ref(&h, &wp, true, Some(&bp), Activation::Gelu, Some(&res)),
            AfterNorm::Planes { .. } => {
                matmul_ref(&h, &wp, true, Some(&bp), Activation::None, None)
            }
        };
        if let (
            AfterNorm::Planes {
                rope: Some(heads), ..
            },
            Some((cos, sin)),
        ) = (after, &tables)
        {
            if p < 2 {
                want = rope_ref(&want, cos, sin, heads, 1);
            }
        }
        let got = plan.read(gpu(), o).unwrap();
        let what = format!("{v:?} norm (gated {gated}) of [{m}, {k}] {ta:?}, {after:?}, out {p}");
        // f16 outputs: their rounding dominates, as for every matmul here (REL); the
        // coop core also rounds the normalised rows to f16 as it stages them, rms 2^-12
        // relative per element, which the K-term sums average down. f32 outputs on the
        // tiled and plain cores: only the order of f32 sums differs from the reference
        // (statistics and products), about 1e-6 relative.
        let rel = match (ta, v) {
            (DType::F32, Variant::Plain | Variant::Tiled | Variant::TiledBroadcast) => 1e-5,
            _ => REL,
        };
        let abs = if rel == REL { 2e-2 } else { 1e-4 };
        assert_close(&what, &got, &want, rel, abs);
    }
}

#[test]
fn a_row_norm_in_the_prologue_matches_the_reference_norm_then_matmul() {
    // M, N off every tile; K = 45 read singly and K = 64 and 36 four at a time; f16 and
    // f32 streams; SwiGLU-gated or not; stacked planes, one layer with an epilogue on
    // a batch of two, and EVA02's q, k, v with RoPE (26 tokens, 2 heads of 8).
    let planes = AfterNorm::Planes {
        planes: 3,
        rope: None,
    };
    let roped = AfterNorm::Planes {
        planes: 3,
        rope: Some(2),
    };
    for v in std::iter::once(Variant::Plain).chain(fast_gemm_variants()) {
        for ta in [DType::F16, DType::F32] {
            check_normed(v, (67, 45, 33), ta, false, planes);
            check_normed(v, (70, 64, 40), ta, true, planes);
            check_normed(v, (19, 36, 24), ta, true, AfterNorm::Single);
            if v != Variant::Plain {
                check_normed(v, (26, 16, 16), ta, false, roped);
            }
        }
    }
}

#[test]
fn a_row_norm_at_eva02_size_matches_the_reference() {
    // The backbone's norm2 -> w1, w2 (1025 x 768 to 2 x 2048) and ffn_ln (gated) -> w3
    // (2048 to 768, with a residual), on the fast cores.
    for v in fast_gemm_variants() {
        check_normed(
            v,
            (1025, 768, 2048),
            DType::F32,
            false,
            AfterNorm::Planes {
                planes: 2,
                rope: None,
            },
        );
        check_normed(v, (1025, 2048, 768), DType::F32, true, AfterNorm::Single);
    }
}

#[test]
fn a_row_norm_rejects_weights_or_a_gate_of_the_wrong_shape() {
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[4, 6], DType::F16);
    let w = pb.input("w", &[1, 3, 6], DType::F16);
    let g5 = pb.input("g5", &[5], DType::F16);
    let g6 = pb.input("g6", &[6], DType::F16);
    let gate = pb.input("gate", &[4, 5], DType::F16);
    let norm = |gamma, gate| {
        Prologue::Norm(RowNorm {
            gamma,
            beta: g6,
            eps: 1e-6,
            gate,
            partials: None,
        })
    };
    for (p, wanted) in [
        (norm(g5, None), "[5]"),
        (norm(g6, Some(gate)), "gate [4, 5]"),
    ] {
        let e = linear_planes(&mut pb, a, p, w, None, DType::F16, Variant::Tiled, None)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("linear_planes:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}

/// A LayerNorm of the output's rows after the epilogue ([`OutNorm`]) against the
/// reference matmul (bias, `act`, a residual) then the reference norm: x [batch, M, K] of
/// dtype `t`, w [N, K] (Linear layout), output of `t`, on core `v` (the rows kernel
/// where it is not a tiled one).
fn check_out_norm(
    v: Variant,
    batch: usize,
    (m, k, n): (usize, usize, usize),
    t: DType,
    act: Activation,
) {
    let mut rng = Rng::new(seed());
    let (xs, ys) = (vec![batch, m, k], vec![batch, m, n]);
    let x = rng.tensor(&xs, 1.0, t);
    let w = rng.tensor(&[n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[n], 0.5, DType::F16);
    let res = rng.tensor(&ys, 1.0, t);
    let (gamma, beta) = norm_weights(&mut rng, n);
    let eps = 1e-5;
    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &xs, t);
    let ri = pb.input("res", &ys, t);
    let wi = pb.constant("w", &w, DType::F16);
    let bi = pb.constant("bias", &bias, DType::F16);
    let norm = OutNorm {
        gamma: pb.constant("gamma", &gamma, DType::F16),
        beta: pb.constant("beta", &beta, DType::F16),
        eps,
    };
    let opt = Matmul {
        trans_b: true,
        epilogue: Epilogue {
            bias: Some(bi),
            act,
            residual: Some(ri),
        },
        out: Some(t),
        out_norm: Some(norm),
        variant: v,
        ..Default::default()
    };
    let y = matmul(&mut pb, xi, wi, &opt).unwrap();
    assert_eq!(pb.len(), 1, "the norm is in the GEMM's dispatch");
    pb.keep(y);
    let plan = pb.finish().unwrap();
    plan.write(gpu(), xi, &x.data).unwrap();
    plan.write(gpu(), ri, &res.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    let got = plan.read(gpu(), y).unwrap();
    let lin = matmul_ref(&x, &w, true, Some(&bias), act, Some(&res));
    let want = layer_norm_ref(&lin, &gamma, &beta, eps);
    let what = format!("{v:?} output norm of [{batch}, {m}, {k}] {t:?} @ [{n}, {k}]^T, {act:?}");
    // f16 outputs: their rounding dominates (REL). f32 outputs: only the order of the
    // f32 sums differs from the reference (the dot products and the statistics), about
    // 1e-6 relative; the reference also sums in f32.
    let (rel, abs) = match t {
        DType::F32 => (1e-5, 1e-4),
        _ => (REL, 2e-2),
    };
    assert_close(&what, &got, &want, rel, abs);
}

#[test]
fn an_output_row_norm_in_the_epilogue_matches_the_reference_matmul_then_norm() {
    // The mask decoder's two queries (K = 256 and the FFN's 2048, N = 256), rows across
    // two workgroups of 8 (9 and 16), N off 256 and at the 512 limit, K odd, a batch of
    // two, f16 and f32.
    let rows = Variant::Plain;
    for t in [DType::F32, DType::F16] {
        check_out_norm(rows, 1, (2, 256, 256), t, Activation::None);
        check_out_norm(rows, 1, (2, 2048, 256), t, Activation::None);
        check_out_norm(rows, 2, (9, 37, 45), t, Activation::Gelu);
        check_out_norm(rows, 1, (16, 64, 512), t, Activation::Relu);
    }
}

#[test]
fn an_output_row_norm_on_the_tiled_cores_matches_the_reference_matmul_then_norm() {
    // The tiles kernel, on each tiled core: rows and columns off the 64 of its blocks
    // (77 rows, 45 columns: one partial block each way) in a batch of two, K odd; more
    // columns than the rows kernel holds (600: ten blocks, the last partial); f16 and f32.
    for v in crate::testing::tiled_gemm_variants() {
        for t in [DType::F32, DType::F16] {
            check_out_norm(v, 2, (77, 37, 45), t, Activation::Gelu);
            check_out_norm(v, 1, (130, 64, 600), t, Activation::Relu);
        }
        // The pixel decoder's post-norm Linears at real size, f16 as it runs them: its
        // 5376 tokens (64^2 + 32^2 + 16^2) through output_proj and out_proj (K = 256) and
        // the FFN's second layer (K = 1536), N = 256.
        check_out_norm(v, 1, (5376, 256, 256), DType::F16, Activation::None);
        check_out_norm(v, 1, (5376, 1536, 256), DType::F16, Activation::None);
    }
}

#[test]
fn an_output_row_norm_refuses_wide_rows_and_a_norm_of_a_as_well() {
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[2, 8], DType::F16);
    let g8 = pb.input("g8", &[8], DType::F16);
    let wide = pb.input("wide", &[OUT_NORM_MAX_N + 1, 8], DType::F16);
    let gw = pb.input("gw", &[OUT_NORM_MAX_N + 1], DType::F16);
    let w = pb.input("w", &[8, 8], DType::F16);
    let out_norm = |g| OutNorm {
        gamma: g,
        beta: g,
        eps: 1e-5,
    };
    let row_norm = Prologue::Norm(RowNorm {
        gamma: g8,
        beta: g8,
        eps: 1e-5,
        gate: None,
        partials: None,
    });
    let cases = [
        (wide, Prologue::None, out_norm(gw), "513 columns"),
        (
            w,
            row_norm,
            out_norm(g8),
            "a row norm of A and of the output",
        ),
    ];
    for (b, prologue, norm, wanted) in cases {
        // The plain core's rows kernel: the tiles kernel takes any width.
        let opt = Matmul {
            trans_b: true,
            prologue,
            out_norm: Some(norm),
            variant: Variant::Plain,
            ..Default::default()
        };
        let e = matmul(&mut pb, a, b, &opt).unwrap_err().to_string();
        assert!(e.starts_with("matmul:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}
