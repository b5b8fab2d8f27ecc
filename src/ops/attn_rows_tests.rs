//! [`attn_rows`] against its reference: the decoders' two self-attention blocks at their
//! real shapes, and odd shapes with every option, in f16 and f32.

use super::*;
use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

/// What a case puts around its attention.
#[derive(Clone, Copy, Debug)]
struct Around {
    norm_in: bool,
    pos: bool,
    qkv_bias: bool,
    norm_out: bool,
}

/// Norm weights off 1 and 0 so that both matter, f16-exact.
fn norm_weights(rng: &mut Rng, n: usize) -> (HostTensor, HostTensor) {
    let g = rng.tensor(&[n], 0.2, DType::F32);
    let gamma = HostTensor::new(
        &[n],
        DType::F16.round(&g.data.iter().map(|g| g + 1.0).collect::<Vec<_>>()),
    );
    (gamma, rng.tensor(&[n], 0.2, DType::F16))
}

/// x [m, w] of dtype `t` (f16-exact values) through the block of `heads` with `around`,
/// q, k, v and o of dtype `t`, the residual and y of `t`; one dispatch against the
/// reference.
fn check(m: usize, w: usize, heads: usize, around: Around, t: DType) {
    let mut rng = Rng::new(seed());
    let x = rng.tensor(&[m, w], 1.0, t);
    let pos = rng.tensor(&[m, w], 1.0, DType::F16);
    let res = rng.tensor(&[m, w], 1.0, t);
    let sd = 1.0 / (w as f32).sqrt();
    let qkv = rng.tensor(&[3, w, w], sd, DType::F16);
    let qkv_b = rng.tensor(&[3, w], 0.5, DType::F16);
    let out = rng.tensor(&[w, w], sd, DType::F16);
    let out_b = rng.tensor(&[w], 0.5, DType::F16);
    let (nin, nout) = (norm_weights(&mut rng, w), norm_weights(&mut rng, w));
    let (eps, scale) = (1e-5, ((w / heads) as f32).powf(-0.5));

    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &[m, w], t);
    let ri = pb.input("res", &[m, w], t);
    let pi = pb.input("pos", &[m, w], DType::F16);
    let mut c = |name: &str, h: &HostTensor| pb.constant(name, h, DType::F16);
    let (qkv_i, qkv_bi, out_i, out_bi) = (
        c("qkv", &qkv),
        c("qkv.b", &qkv_b),
        c("out", &out),
        c("out.b", &out_b),
    );
    let mut norm = |(g, b): &(HostTensor, HostTensor), name: &str| OutNorm {
        gamma: c(&format!("{name}.g"), g),
        beta: c(&format!("{name}.b"), b),
        eps,
    };
    let block = AttnRows {
        norm_in: around.norm_in.then(|| norm(&nin, "in")),
        pos: around.pos.then_some(pi),
        qkv: qkv_i,
        qkv_bias: around.qkv_bias.then_some(qkv_bi),
        heads,
        scale,
        out: out_i,
        out_bias: Some(out_bi),
        residual: ri,
        norm_out: around.norm_out.then(|| norm(&nout, "out")),
        inner: t,
    };
    let y = attn_rows(&mut pb, xi, &block).unwrap();
    assert_eq!(pb.len(), 1, "the whole block is one dispatch");
    pb.keep(y);
    let plan = pb.finish().unwrap();
    let got = run_plan(&plan, &[(xi, &x), (ri, &res), (pi, &pos)], y);

    fn with(
        on: bool,
        (g, b): &(HostTensor, HostTensor),
        eps: f32,
    ) -> Option<(&HostTensor, &HostTensor, f32)> {
        on.then_some((g, b, eps))
    }
    let want = attn_rows_ref(
        &x,
        &RefBlock {
            norm_in: with(around.norm_in, &nin, eps),
            pos: around.pos.then_some(&pos),
            qkv: &qkv,
            qkv_bias: around.qkv_bias.then_some(&qkv_b),
            heads,
            scale,
            out: &out,
            out_bias: Some(&out_b),
            residual: &res,
            norm_out: with(around.norm_out, &nout, eps),
        },
    );
    let what = format!("attn_rows [{m}, {w}] {t:?}, {heads} heads, {around:?}");
    // f32: only the order of the f32 sums differs from the reference (dot products,
    // softmax and statistics), about 1e-6 relative. f16: q, k, v and the attention's
    // output are rounded to f16 as the unfused dispatches store them (2^-11 relative),
    // where the reference keeps f32; the same bounds as matmul's f16 tests
    // (matmul_tests::REL) and mlp_rows'.
    let (rel, abs) = match t {
        DType::F32 => (1e-5, 1e-4),
        _ => (2e-3, 2e-2),
    };
    assert_close(&what, &got, &want, rel, abs);
}

#[test]
fn the_decoders_blocks_at_their_real_shapes_match_the_reference() {
    for t in [DType::F32, DType::F16] {
        // The mask decoder's: two queries of 256 in 8 heads, the query embedding added to
        // q's and k's input, biases everywhere, then norms.1.
        let mask = Around {
            norm_in: false,
            pos: true,
            qkv_bias: true,
            norm_out: true,
        };
        check(2, 256, 8, mask, t);
        // The context decoders': norm1 first, 4 heads, no q/k/v biases, no norm after.
        let context = Around {
            norm_in: true,
            pos: false,
            qkv_bias: false,
            norm_out: false,
        };
        check(2, 256, 4, context, t);
    }
}

#[test]
fn odd_shapes_with_every_option_match_the_reference() {
    // Widths past 256 and not multiples of 4 (3 W = 900 columns: four strides of the
    // workgroup), heads of 50, 7 and 7 columns, 1, 3 and 16 rows.
    let all = Around {
        norm_in: true,
        pos: true,
        qkv_bias: true,
        norm_out: true,
    };
    let bare = Around {
        norm_in: false,
        pos: false,
        qkv_bias: false,
        norm_out: false,
    };
    for t in [DType::F32, DType::F16] {
        check(3, 300, 6, all, t);
        check(1, 300, 6, bare, t);
        check(16, 21, 3, all, t);
        check(3, 35, 5, bare, t);
    }
}

#[test]
fn attn_rows_refuses_what_it_cannot_run() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[2, 8], DType::F32);
    let tall = pb.input("tall", &[17, 8], DType::F32);
    let qkv = pb.constant("qkv", &HostTensor::zeros(&[3, 8, 8]), DType::F16);
    let out = pb.constant("out", &HostTensor::zeros(&[8, 8]), DType::F16);
    let bad = pb.constant("bad", &HostTensor::zeros(&[8, 9]), DType::F16);
    let g = pb.constant("g", &HostTensor::zeros(&[7]), DType::F16);
    let block = AttnRows {
        norm_in: None,
        pos: None,
        qkv,
        qkv_bias: None,
        heads: 2,
        scale: 0.5,
        out,
        out_bias: None,
        residual: x,
        norm_out: None,
        inner: DType::F32,
    };
    let norm = OutNorm {
        gamma: g,
        beta: g,
        eps: 1e-5,
    };
    let cases = [
        (x, AttnRows { out: bad, ..block }, "the output weights"),
        (x, AttnRows { qkv: out, ..block }, "the stacked q, k, v"),
        (
            x,
            AttnRows {
                pos: Some(tall),
                ..block
            },
            "pos must be",
        ),
        (
            x,
            AttnRows {
                norm_out: Some(norm),
                ..block
            },
            "gamma",
        ),
        (x, AttnRows { heads: 3, ..block }, "do not fit"),
        (
            tall,
            AttnRows {
                residual: tall,
                ..block
            },
            "do not fit",
        ),
    ];
    for (x, a, wanted) in cases {
        let e = attn_rows(&mut pb, x, &a).unwrap_err().to_string();
        assert!(e.starts_with("attn_rows:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}
