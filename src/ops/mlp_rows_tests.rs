//! [`mlp_rows`] against its reference: the model's three chains at their real shapes,
//! and odd shapes over several workgroups, in f16 and f32.

use super::*;
use crate::testing::{assert_close, gpu, norm_weights, run_plan, seed, Rng};

/// What a case puts around its layers.
#[derive(Clone, Copy, Debug)]
struct Around {
    norm_in: bool,
    residual: bool,
    norm_out: bool,
}

/// x [m, widths[0]] of dtype `t` (f16-exact values) through layers of `widths[1..]` with
/// `acts`, each with a bias but the second, `around` as given, output of `ty`; one
/// dispatch against the reference.
fn check(m: usize, widths: &[usize], acts: &[Activation], around: Around, (t, ty): (DType, DType)) {
    let mut rng = Rng::new(seed());
    let (k, n) = (widths[0], *widths.last().unwrap());
    let x = rng.tensor(&[m, k], 1.0, t);
    let res = rng.tensor(&[m, n], 1.0, ty);
    let mut ws = Vec::new();
    for (i, pair) in widths.windows(2).enumerate() {
        let w = rng.tensor(
            &[pair[1], pair[0]],
            1.0 / (pair[0] as f32).sqrt(),
            DType::F16,
        );
        let b = (i != 1).then(|| rng.tensor(&[pair[1]], 0.5, DType::F16));
        ws.push((w, b));
    }
    let nin = norm_weights(&mut rng, k);
    let nout = norm_weights(&mut rng, n);
    let eps = 1e-5;

    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &[m, k], t);
    let ri = pb.input("res", &[m, n], ty);
    let mut mlp = RowMlp::default();
    for (i, (w, b)) in ws.iter().enumerate() {
        let bias = b
            .as_ref()
            .map(|b| pb.constant(&format!("b{i}"), b, DType::F16));
        mlp.layers.push(RowLayer {
            w: pb.constant(&format!("w{i}"), w, DType::F16),
            bias,
            act: acts[i],
        });
    }
    let mut norm = |(g, b): &(HostTensor, HostTensor), name: &str| OutNorm {
        gamma: pb.constant(&format!("{name}.g"), g, DType::F16),
        beta: pb.constant(&format!("{name}.b"), b, DType::F16),
        eps,
    };
    mlp.norm_in = around.norm_in.then(|| norm(&nin, "in"));
    mlp.norm_out = around.norm_out.then(|| norm(&nout, "out"));
    mlp.residual = around.residual.then_some(ri);
    mlp.out = Some(ty);
    let y = mlp_rows(&mut pb, xi, &mlp).unwrap();
    assert_eq!(pb.len(), 1, "the whole chain is one dispatch");
    pb.keep(y);
    let plan = pb.finish().unwrap();
    let got = run_plan(&plan, &[(xi, &x), (ri, &res)], y);

    let layers: Vec<RefLayer<'_>> = ws
        .iter()
        .zip(acts)
        .map(|((w, b), &act)| (w, b.as_ref(), act))
        .collect();
    fn with(
        on: bool,
        (g, b): &(HostTensor, HostTensor),
        eps: f32,
    ) -> Option<(&HostTensor, &HostTensor, f32)> {
        on.then_some((g, b, eps))
    }
    let want = mlp_rows_ref(
        &x,
        with(around.norm_in, &nin, eps),
        &layers,
        around.residual.then_some(&res),
        with(around.norm_out, &nout, eps),
    );
    let what =
        format!("mlp_rows [{m}, {k}] {t:?} through {widths:?} to {ty:?}, {acts:?}, {around:?}");
    // f32: only the order of the f32 sums differs from the reference (dot products and
    // statistics), about 1e-6 relative. f16: every layer's output is rounded to f16 as
    // the unfused layers store it (2^-11 relative), where the reference keeps f32; the
    // same bounds as matmul's f16 tests (matmul_tests::REL) and its output norm's.
    let (rel, abs) = match ty {
        DType::F32 => (1e-5, 1e-4),
        _ => (2e-3, 2e-2),
    };
    assert_close(&what, &got, &want, rel, abs);
}

const NONE: Activation = Activation::None;
const RELU: Activation = Activation::Relu;
const GELU: Activation = Activation::Gelu;

#[test]
fn the_models_chains_at_their_real_shapes_match_the_reference() {
    let plain = Around {
        norm_in: false,
        residual: false,
        norm_out: false,
    };
    // f16 to f32: the mask embedding of f16 queries (Precision::mask_embed alone).
    for t in [
        (DType::F32, DType::F32),
        (DType::F16, DType::F16),
        (DType::F16, DType::F32),
    ] {
        // mask_embed after post_norm: two queries, three 256-wide layers.
        let embed = Around {
            norm_in: true,
            ..plain
        };
        check(2, &[256, 256, 256, 256], &[RELU, RELU, NONE], embed, t);
        // The transformer decoder's FFN: 256 -> 1536 -> 256, residual, post-norm.
        let ffn = Around {
            residual: true,
            norm_out: true,
            ..plain
        };
        check(2, &[256, 1536, 256], &[RELU, NONE], ffn, t);
        // The context decoder's MLP: norm3, 256 -> 1024 (GELU) -> 256, residual.
        let mlp = Around {
            norm_in: true,
            residual: true,
            ..plain
        };
        check(2, &[256, 1024, 256], &[GELU, NONE], mlp, t);
    }
}

#[test]
fn odd_shapes_over_several_workgroups_match_the_reference() {
    // 9 and 16 rows of widths under 256 and not multiples of 4: 8 rows a workgroup, so
    // the last workgroup is part empty; one layer, and three.
    let every = [
        Around {
            norm_in: true,
            residual: true,
            norm_out: false,
        },
        Around {
            norm_in: false,
            residual: true,
            norm_out: true,
        },
    ];
    for t in [(DType::F32, DType::F32), (DType::F16, DType::F16)] {
        for around in every {
            check(9, &[37, 45, 29, 3], &[GELU, RELU, NONE], around, t);
            check(16, &[300, 19], &[RELU], around, t);
        }
    }
}

#[test]
fn mlp_rows_refuses_what_it_cannot_chain() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[2, 8], DType::F32);
    let tall = pb.input("tall", &[17, 8], DType::F32);
    let w = pb.constant("w", &HostTensor::zeros(&[8, 8]), DType::F16);
    let w9 = pb.constant("w9", &HostTensor::zeros(&[8, 9]), DType::F16);
    let g = pb.constant("g", &HostTensor::zeros(&[8]), DType::F16);
    let layer = |w| RowLayer {
        w,
        bias: None,
        act: NONE,
    };
    let norm = OutNorm {
        gamma: g,
        beta: g,
        eps: 1e-5,
    };
    let cases = [
        (x, RowMlp::default(), "0 layers"),
        (
            x,
            RowMlp {
                layers: vec![layer(w); 4],
                ..Default::default()
            },
            "4 layers",
        ),
        (
            x,
            RowMlp {
                layers: vec![layer(w), layer(w9)],
                ..Default::default()
            },
            "layer 1",
        ),
        (
            x,
            RowMlp {
                layers: vec![layer(w)],
                norm_in: Some(norm),
                norm_out: Some(norm),
                ..Default::default()
            },
            "together",
        ),
        (
            tall,
            RowMlp {
                layers: vec![layer(w)],
                ..Default::default()
            },
            "do not fit",
        ),
    ];
    for (x, mlp, wanted) in cases {
        let e = mlp_rows(&mut pb, x, &mlp).unwrap_err().to_string();
        assert!(e.starts_with("mlp_rows:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}

/// A chain after a residual Linear ([`RowMlp::pre`]): x [m, k] of `t`, a [m, kp], the
/// Linear [k, kp] (with a bias where `bias`), the chain through `widths` (ending at k)
/// with `acts`, x's norm first where `norm_in`. In one plan, the fused dispatch and what
/// it replaces (the plain-core GEMM with x as its residual, then the chain with its
/// output as the residual): the same bits, and the reference's values.
fn check_pre(
    (m, kp, k): (usize, usize, usize),
    widths: &[usize],
    acts: &[Activation],
    (bias, norm_in): (bool, bool),
    t: DType,
) {
    use crate::ops::gemm::{Epilogue, Variant};
    use crate::ops::matmul::{matmul, matmul_ref, Matmul};
    use crate::testing::{assert_same_bits, run_plan_outputs};
    let mut rng = Rng::new(seed());
    let x = rng.tensor(&[m, k], 1.0, t);
    let a = rng.tensor(&[m, kp], 1.0, t);
    let pw = rng.tensor(&[k, kp], 1.0 / (kp as f32).sqrt(), DType::F16);
    let pbias = rng.tensor(&[k], 0.5, DType::F16);
    let mut dims = vec![k];
    dims.extend_from_slice(widths);
    let ws: Vec<(HostTensor, HostTensor)> = dims
        .windows(2)
        .map(|d| {
            let w = rng.tensor(&[d[1], d[0]], 1.0 / (d[0] as f32).sqrt(), DType::F16);
            (w, rng.tensor(&[d[1]], 0.5, DType::F16))
        })
        .collect();
    let (g, b) = norm_weights(&mut rng, k);
    let eps = 1e-5;

    let mut pb = PlanBuilder::new(gpu());
    let (xi, ai) = (pb.input("x", &[m, k], t), pb.input("a", &[m, kp], t));
    let pwi = pb.constant("pw", &pw, DType::F16);
    let pbi = bias.then(|| pb.constant("pb", &pbias, DType::F16));
    let mut mlp = RowMlp {
        out: Some(t),
        ..Default::default()
    };
    for (i, (w, b)) in ws.iter().enumerate() {
        mlp.layers.push(RowLayer {
            w: pb.constant(&format!("w{i}"), w, DType::F16),
            bias: Some(pb.constant(&format!("b{i}"), b, DType::F16)),
            act: acts[i],
        });
    }
    mlp.norm_in = norm_in.then(|| OutNorm {
        gamma: pb.constant("g", &g, DType::F16),
        beta: pb.constant("b", &b, DType::F16),
        eps,
    });
    let opt = Matmul {
        trans_b: true,
        epilogue: Epilogue {
            bias: pbi,
            residual: Some(xi),
            ..Default::default()
        },
        out: Some(t),
        variant: Variant::Plain,
        ..Default::default()
    };
    let h = matmul(&mut pb, ai, pwi, &opt).unwrap();
    let apart = RowMlp {
        residual: Some(h),
        ..mlp.clone()
    };
    let apart = mlp_rows(&mut pb, h, &apart).unwrap();
    let pre = RowPre {
        a: ai,
        w: pwi,
        bias: pbi,
    };
    let fused = RowMlp {
        pre: Some(pre),
        ..mlp
    };
    let fused = mlp_rows(&mut pb, xi, &fused).unwrap();
    pb.keep(apart);
    pb.keep(fused);
    let plan = pb.finish().unwrap();
    let [got, apart] = run_plan_outputs(&plan, &[(xi, &x), (ai, &a)], [fused, apart]);
    let what = format!("mlp_rows after [{m}, {kp}] @ [{kp}, {k}] {t:?}, {widths:?} {acts:?}");
    assert_same_bits(&format!("{what}: fused against apart"), &got, &apart);

    let h = matmul_ref(&a, &pw, true, bias.then_some(&pbias), NONE, Some(&x));
    let layers: Vec<RefLayer<'_>> = ws
        .iter()
        .zip(acts)
        .map(|((w, b), &act)| (w, Some(b), act))
        .collect();
    let nin = norm_in.then_some((&g, &b, eps));
    let want = mlp_rows_ref(&h, nin, &layers, Some(&h), None);
    // As `check`'s bounds: f32 differs from the reference only in the order of its f32
    // sums; f16 rounds the Linear's output and every layer's to f16 where the reference
    // keeps f32.
    let (rel, abs) = match t {
        DType::F32 => (1e-5, 1e-4),
        _ => (2e-3, 2e-2),
    };
    assert_close(&what, &got, &want, rel, abs);
}

#[test]
fn a_linear_before_the_chain_gives_the_gemm_and_the_chains_bits() {
    // The context decoders': their cross-attention's output projection [2, 256] @
    // [256, 256] with its bias, norm3, 256 -> 1024 (GELU) -> 256.
    check_pre(
        (2, 256, 256),
        &[1024, 256],
        &[GELU, NONE],
        (true, true),
        DType::F32,
    );
    // Odd: widths not multiples of 4, one, two and three layers, 16 rows over two
    // workgroups, with and without the bias and the norm, f16 and f32.
    for t in [DType::F32, DType::F16] {
        check_pre((5, 37, 20), &[33, 20], &[RELU, NONE], (false, true), t);
        check_pre((16, 9, 12), &[12], &[NONE], (true, false), t);
        let acts = [GELU, RELU, NONE];
        check_pre((3, 40, 24), &[17, 30, 24], &acts, (true, true), t);
    }
}

#[test]
fn a_linear_before_the_chain_is_refused_where_it_does_not_fit() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[2, 8], DType::F32);
    let x16 = pb.input("x16", &[2, 8], DType::F16);
    let a = pb.input("a", &[2, 5], DType::F32);
    let w = pb.constant("w", &HostTensor::zeros(&[8, 8]), DType::F16);
    let w6 = pb.constant("w6", &HostTensor::zeros(&[6, 8]), DType::F16);
    let pw = pb.constant("pw", &HostTensor::zeros(&[8, 5]), DType::F16);
    let pw4 = pb.constant("pw4", &HostTensor::zeros(&[8, 4]), DType::F16);
    let layer = |w| RowLayer {
        w,
        bias: None,
        act: NONE,
    };
    let pre = |w| Some(RowPre { a, w, bias: None });
    let mlp = |layers, pre, residual| RowMlp {
        layers,
        pre,
        residual,
        ..Default::default()
    };
    let cases = [
        (x, mlp(vec![layer(w)], pre(pw4), None), "must be [2, KP]"),
        (x, mlp(vec![layer(w)], pre(pw), Some(x)), "no residual"),
        (x, mlp(vec![layer(w6)], pre(pw), None), "6 columns"),
        (x16, mlp(vec![layer(w)], pre(pw), None), "F16"),
    ];
    for (x, m, wanted) in cases {
        let m = RowMlp {
            out: Some(DType::F32),
            ..m
        };
        let e = mlp_rows(&mut pb, x, &m).unwrap_err().to_string();
        assert!(e.starts_with("mlp_rows:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}
