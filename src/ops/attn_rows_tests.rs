//! [`attn_rows`] against its reference: the decoders' two self-attention blocks at their
//! real shapes (the mask decoder's with its cross-attention's output projection before
//! and its FFN after), and odd shapes with every option, in f16 and f32.

use super::*;
use crate::testing::{assert_close, gpu, norm_weights, run_plan, seed, Rng};

/// What a case puts around its attention.
#[derive(Clone, Copy, Debug)]
struct Around {
    pre: bool,
    norm_in: bool,
    pos: bool,
    qkv_bias: bool,
    norm_out: bool,
    /// The FFN's width and activation.
    ffn: Option<(usize, Activation)>,
}

/// x [m, w] of dtype `t` (f16-exact values) through the block of `heads` with `around`,
/// every row between layers of dtype `t`; one dispatch against the reference.
fn check(m: usize, w: usize, heads: usize, around: Around, t: DType) {
    let mut rng = Rng::new(seed());
    let x = rng.tensor(&[m, w], 1.0, t);
    let pos = rng.tensor(&[m, w], 1.0, DType::F16);
    let res = rng.tensor(&[m, w], 1.0, t);
    let sd = 1.0 / (w as f32).sqrt();
    let (fw, act) = around.ffn.unwrap_or((1, Activation::None));
    // q/k/v, their biases, out, its bias, pre, its bias, fc1, its bias, fc2, its bias.
    let host = [
        rng.tensor(&[3, w, w], sd, DType::F16),
        rng.tensor(&[3, w], 0.5, DType::F16),
        rng.tensor(&[w, w], sd, DType::F16),
        rng.tensor(&[w], 0.5, DType::F16),
        rng.tensor(&[w, w], sd, DType::F16),
        rng.tensor(&[w], 0.5, DType::F16),
        rng.tensor(&[fw, w], sd, DType::F16),
        rng.tensor(&[fw], 0.5, DType::F16),
        rng.tensor(&[w, fw], 1.0 / (fw as f32).sqrt(), DType::F16),
        rng.tensor(&[w], 0.5, DType::F16),
    ];
    // pre, in, out, ffn.
    let norms: Vec<(HostTensor, HostTensor)> = (0..4).map(|_| norm_weights(&mut rng, w)).collect();
    let (eps, scale) = (1e-5, ((w / heads) as f32).powf(-0.5));

    let mut pb = PlanBuilder::new(gpu());
    let xi = pb.input("x", &[m, w], t);
    let ri = pb.input("res", &[m, w], t);
    let pi = pb.input("pos", &[m, w], DType::F16);
    let c: Vec<TensorId> = host
        .iter()
        .enumerate()
        .map(|(i, h)| pb.constant(&format!("c{i}"), h, DType::F16))
        .collect();
    let n: Vec<OutNorm> = norms
        .iter()
        .enumerate()
        .map(|(i, (g, b))| OutNorm {
            gamma: pb.constant(&format!("n{i}.g"), g, DType::F16),
            beta: pb.constant(&format!("n{i}.b"), b, DType::F16),
            eps,
        })
        .collect();
    let block = AttnRows {
        pre: around.pre.then_some(PreLayer {
            w: c[4],
            bias: Some(c[5]),
            residual: ri,
            norm: n[0],
        }),
        norm_in: around.norm_in.then_some(n[1]),
        pos: around.pos.then_some(pi),
        qkv: c[0],
        qkv_bias: around.qkv_bias.then_some(c[1]),
        heads,
        scale,
        out: c[2],
        out_bias: Some(c[3]),
        norm_out: around.norm_out.then_some(n[2]),
        ffn: around.ffn.map(|_| FfnTail {
            fc1: c[6],
            fc1_bias: c[7],
            act,
            fc2: c[8],
            fc2_bias: c[9],
            norm: n[3],
        }),
        inner: t,
        out_dtype: t,
    };
    let y = attn_rows(&mut pb, xi, &block).unwrap();
    assert_eq!(pb.len(), 1, "the whole block is one dispatch");
    pb.keep(y);
    let plan = pb.finish().unwrap();
    let got = run_plan(&plan, &[(xi, &x), (ri, &res), (pi, &pos)], y);

    let rn = |i: usize| -> RefNorm<'_> { (&norms[i].0, &norms[i].1, eps) };
    let want = attn_rows_ref(
        &x,
        &RefBlock {
            pre: around.pre.then(|| (&host[4], Some(&host[5]), &res, rn(0))),
            norm_in: around.norm_in.then(|| rn(1)),
            pos: around.pos.then_some(&pos),
            qkv: &host[0],
            qkv_bias: around.qkv_bias.then_some(&host[1]),
            heads,
            scale,
            out: &host[2],
            out_bias: Some(&host[3]),
            norm_out: around.norm_out.then(|| rn(2)),
            ffn: around
                .ffn
                .map(|_| (&host[6], &host[7], act, &host[8], &host[9], rn(3))),
        },
    );
    let what = format!("attn_rows [{m}, {w}] {t:?}, {heads} heads, {around:?}");
    // f32: only the order of the f32 sums differs from the reference (dot products,
    // softmax and statistics), about 1e-6 relative. f16: the rows between the layers are
    // rounded to f16 as the unfused dispatches store them (2^-11 relative), where the
    // reference keeps f32; the same bounds as matmul's f16 tests (matmul_tests::REL) and
    // mlp_rows'.
    let (rel, abs) = match t {
        DType::F32 => (1e-5, 1e-4),
        _ => (2e-3, 2e-2),
    };
    assert_close(&what, &got, &want, rel, abs);
}

const BARE: Around = Around {
    pre: false,
    norm_in: false,
    pos: false,
    qkv_bias: false,
    norm_out: false,
    ffn: None,
};

#[test]
fn the_decoders_blocks_at_their_real_shapes_match_the_reference() {
    for t in [DType::F32, DType::F16] {
        // The mask decoder's: two queries of 256 in 8 heads after the cross-attention's
        // output projection and norms.0, the query embedding added to q's and k's input,
        // biases everywhere, norms.1, then the FFN (256 -> 1536 -> 256) and norms.2.
        let mask = Around {
            pre: true,
            pos: true,
            qkv_bias: true,
            norm_out: true,
            ffn: Some((1536, Activation::Relu)),
            ..BARE
        };
        check(2, 256, 8, mask, t);
        // The context decoders': norm1 first, 4 heads, no q/k/v biases, no norm after.
        let context = Around {
            norm_in: true,
            ..BARE
        };
        check(2, 256, 4, context, t);
    }
}

#[test]
fn odd_shapes_with_every_option_match_the_reference() {
    // Widths past 256 and not multiples of 4 (3 W = 900 columns: four strides of the
    // workgroup), heads of 50, 7 and 7 columns, FFNs of 37 and 300, 1, 3 and 16 rows.
    let all = Around {
        pre: true,
        norm_in: true,
        pos: true,
        qkv_bias: true,
        norm_out: true,
        ffn: Some((37, Activation::Gelu)),
    };
    for t in [DType::F32, DType::F16] {
        check(3, 300, 6, all, t);
        check(1, 300, 6, BARE, t);
        let wide = Around {
            ffn: Some((300, Activation::Relu)),
            ..all
        };
        check(16, 21, 3, wide, t);
        check(3, 35, 5, BARE, t);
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
        pre: None,
        norm_in: None,
        pos: None,
        qkv,
        qkv_bias: None,
        heads: 2,
        scale: 0.5,
        out,
        out_bias: None,
        norm_out: None,
        ffn: None,
        inner: DType::F32,
        out_dtype: DType::F32,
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
        (tall, block, "do not fit"),
        (
            x,
            AttnRows {
                out_dtype: DType::F16,
                ..block
            },
            "x is the residual",
        ),
        (
            x,
            AttnRows {
                ffn: Some(FfnTail {
                    fc1: bad,
                    fc1_bias: g,
                    act: Activation::Relu,
                    fc2: bad,
                    fc2_bias: g,
                    norm,
                }),
                ..block
            },
            "the FFN's first",
        ),
    ];
    for (x, a, wanted) in cases {
        let e = attn_rows(&mut pb, x, &a).unwrap_err().to_string();
        assert!(e.starts_with("attn_rows:") && e.contains(wanted), "{e}");
    }
    assert_eq!(pb.len(), 0);
}
