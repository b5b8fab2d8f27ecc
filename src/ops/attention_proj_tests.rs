//! The split attention with its queries' Linear inside, against the GEMM and the split
//! attention it replaces (bit for bit) and the CPU reference.

use super::super::{attention, attention_ref, Attention, Kernel};
use super::*;
use crate::ops::activation::Activation;
use crate::ops::gemm::Variant;
use crate::ops::layer_norm::layer_norm_ref;
use crate::ops::matmul::{self, matmul_ref, Prologue, RowNorm};
use crate::tensor::HostTensor;
use crate::testing::{
    assert_close, assert_same_bits, gpu, norm_weights, run_plan_outputs, seed, Rng,
};

/// How a case's queries read x.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Read {
    AsIs,
    Add,
    Norm,
}

struct Case {
    nq: usize,
    k: usize,
    heads: usize,
    head_dim: usize,
    nk: usize,
    read: Read,
    bias: bool,
    mask: bool,
    /// x's, k's and v's dtype (the weights are f16).
    x: DType,
    /// The added tensor's.
    add: DType,
}

const EPS: f32 = 1e-5;

/// The host inputs of a case: x, w, bias, the added tensor, gamma and beta, k, v, mask.
struct Inputs {
    x: HostTensor,
    w: HostTensor,
    bias: HostTensor,
    add: HostTensor,
    gamma: HostTensor,
    beta: HostTensor,
    k: HostTensor,
    v: HostTensor,
    mask: HostTensor,
}

fn inputs(c: &Case, rng: &mut Rng) -> Inputs {
    let n = c.heads * c.head_dim;
    let (gamma, beta) = norm_weights(rng, c.k);
    // A mask hiding about half the keys, one row hiding every key (which then attends
    // to all of them).
    let mut mask: Vec<f32> = (0..c.nq * c.nk)
        .map(|_| if rng.uniform() < 0.5 { 1.0 } else { 0.0 })
        .collect();
    mask[..c.nk].iter_mut().for_each(|m| *m = 1.0);
    Inputs {
        x: rng.tensor(&[c.nq, c.k], 1.0, c.x),
        // Weights of a Linear's scale, so that the queries' scores are O(1).
        w: rng.tensor(&[n, c.k], (c.k as f32).powf(-0.5), DType::F16),
        bias: rng.tensor(&[n], 0.1, DType::F16),
        add: rng.tensor(&[c.nq, c.k], 1.0, c.add),
        gamma,
        beta,
        k: rng.tensor(&[c.nk, n], 1.0, c.x),
        v: rng.tensor(&[c.nk, n], 1.0, c.x),
        mask: HostTensor::new(&[c.nq, c.nk], mask),
    }
}

/// Runs the case both ways in one plan: the queries' GEMM on the plain core (as the
/// decoders record it, `linear_planes`) then the split attention, and the projected
/// attention. Returns (projected, apart).
fn run_gpu(c: &Case, h: &Inputs) -> (HostTensor, HostTensor) {
    let ctx = gpu();
    let mut pb = PlanBuilder::new(ctx);
    let n = c.heads * c.head_dim;
    let x = pb.input("x", &h.x.shape, c.x);
    let w = pb.input("w", &h.w.shape, DType::F16);
    let bias = pb.input("bias", &h.bias.shape, DType::F16);
    let add = pb.input("add", &h.add.shape, c.add);
    let gamma = pb.input("gamma", &h.gamma.shape, DType::F16);
    let beta = pb.input("beta", &h.beta.shape, DType::F16);
    let k = pb.input("k", &h.k.shape, c.x);
    let v = pb.input("v", &h.v.shape, c.x);
    let mask = pb.input("mask", &h.mask.shape, c.x);
    let opt = Attention {
        heads: c.heads,
        scale: (c.head_dim as f32).powf(-0.5),
        mask: c.mask.then_some(mask),
        kernel: Kernel::Auto,
    };
    let input = match c.read {
        Read::AsIs => QueryInput::AsIs,
        Read::Add => QueryInput::Add(add),
        Read::Norm => QueryInput::Norm {
            gamma,
            beta,
            eps: EPS,
        },
    };
    let proj = QueryProj {
        w,
        bias: c.bias.then_some(bias),
        input,
    };
    let fused = projected_attention(&mut pb, x, &proj, [k, v], &opt).unwrap();
    let prologue = match c.read {
        Read::AsIs => Prologue::None,
        Read::Add => Prologue::Add(add, 1),
        Read::Norm => Prologue::Norm(RowNorm {
            gamma,
            beta,
            eps: EPS,
            gate: None,
            partials: None,
        }),
    };
    let w3 = pb.view("w3", w, &[1, n, c.k]);
    let b2 = pb.view("b2", bias, &[1, n]);
    let b2 = c.bias.then_some(b2);
    let planes = matmul::linear_planes(&mut pb, x, prologue, w3, b2, c.x, Variant::Plain, None);
    let q = planes.unwrap().remove(0);
    let apart = attention(&mut pb, q, k, v, &opt).unwrap();
    pb.keep(fused);
    pb.keep(apart);
    let plan = pb.finish().unwrap();
    let ins = [
        (x, &h.x),
        (w, &h.w),
        (bias, &h.bias),
        (add, &h.add),
        (gamma, &h.gamma),
        (beta, &h.beta),
        (k, &h.k),
        (v, &h.v),
        (mask, &h.mask),
    ];
    let [f, a] = run_plan_outputs(&plan, &ins, [fused, apart]);
    (f, a)
}

/// The CPU reference: the queries (rounded to x's dtype, as stored) then the attention.
fn reference(c: &Case, h: &Inputs) -> HostTensor {
    let xin = match c.read {
        Read::AsIs => h.x.clone(),
        Read::Add => {
            let sum = h.x.data.iter().zip(&h.add.data).map(|(a, b)| a + b);
            HostTensor::new(&h.x.shape, sum.collect())
        }
        Read::Norm => layer_norm_ref(&h.x, &h.gamma, &h.beta, EPS),
    };
    let bias = c.bias.then_some(&h.bias);
    let q = matmul_ref(&xin, &h.w, true, bias, Activation::None, None);
    let q = HostTensor::new(&q.shape, c.x.round(&q.data));
    let scale = (c.head_dim as f32).powf(-0.5);
    attention_ref(&q, &h.k, &h.v, c.heads, scale, c.mask.then_some(&h.mask))
}

fn check(c: &Case, rng: &mut Rng) {
    let h = inputs(c, rng);
    let (fused, apart) = run_gpu(c, &h);
    let what = format!(
        "{}q x {}k, K {}, {}x{}, {:?} bias={} mask={} x {:?}",
        c.nq, c.nk, c.k, c.heads, c.head_dim, c.read, c.bias, c.mask, c.x
    );
    assert_same_bits(&format!("projected against apart, {what}"), &fused, &apart);
    let want = reference(c, &h);
    match c.x {
        // f16 queries and output: a query within an f16 rounding of the reference's
        // (the f32 sums differ in order, so a query can round the other way), and the
        // output's own f16 rounding: the attention tests' f16 bound.
        DType::F16 => drop(assert_close(&what, &fused, &want, 2e-3, 1e-2)),
        // f32: the queries' K-term f32 sums in another order than the reference's
        // (relative 2^-24 K, 1.5e-5 at K = 256) move the scores by as much relative to
        // their size (|s| of a few), which the softmax passes on to the weights.
        _ => drop(assert_close(&what, &fused, &want, 1e-4, 1e-4)),
    }
}

#[test]
fn projected_queries_are_the_gemms_at_the_decoders_shapes() {
    let mut rng = Rng::new(seed());
    // The mask decoder's cross-attention: 2 queries plus their position embedding, 8
    // heads of 32, against the 16², 32² and 64² levels with the hidden keys; the context
    // decoders': 2 anchors LayerNorm-ed, no bias, 4 heads of 64 against 1025 tokens.
    for nk in [256, 1024, 4096] {
        let c = Case {
            nq: 2,
            k: 256,
            heads: 8,
            head_dim: 32,
            nk,
            read: Read::Add,
            bias: true,
            mask: true,
            // The queries' f32 stream and their f16 position embedding.
            x: DType::F32,
            add: DType::F16,
        };
        check(&c, &mut rng);
    }
    let c = Case {
        nq: 2,
        k: 256,
        heads: 4,
        head_dim: 64,
        nk: 1025,
        read: Read::Norm,
        bias: false,
        mask: false,
        x: DType::F32,
        add: DType::F16,
    };
    check(&c, &mut rng);
}

#[test]
fn projected_queries_are_the_gemms_at_odd_shapes() {
    // Odd K, Nq and Nk, every way of reading x, with and without a bias and a mask, f16
    // and f32, an added tensor of x's dtype and of the other, 16 queries (the split
    // kernel's most) and 1.
    let mut rng = Rng::new(seed());
    let other = |t| match t {
        DType::F16 => DType::F32,
        _ => DType::F16,
    };
    for read in [Read::AsIs, Read::Add, Read::Norm] {
        for (bias, mask, same) in [(false, true, true), (true, false, false)] {
            for x in [DType::F16, DType::F32] {
                let add = if same { x } else { other(x) };
                for (nq, k, heads, head_dim, nk) in
                    [(5, 37, 3, 12, 77), (16, 20, 1, 16, 3), (1, 9, 2, 8, 1)]
                {
                    let c = Case {
                        nq,
                        k,
                        heads,
                        head_dim,
                        nk,
                        read,
                        bias,
                        mask,
                        x,
                        add,
                    };
                    check(&c, &mut rng);
                }
            }
        }
    }
}

#[test]
fn projected_attention_refuses_what_it_cannot_run() {
    let mut pb = PlanBuilder::new(gpu());
    let x = pb.input("x", &[2, 16], DType::F32);
    let many = pb.input("many", &[17, 16], DType::F32);
    let w = pb.input("w", &[8, 16], DType::F16);
    let narrow = pb.input("narrow", &[8, 12], DType::F16);
    let kv = pb.input("kv", &[10, 8], DType::F32);
    let short = pb.input("short", &[12], DType::F16);
    let wide = pb.input("wide", &[2, 17], DType::F32);
    let opt = Attention {
        heads: 2,
        scale: 0.5,
        mask: None,
        kernel: Kernel::Auto,
    };
    let proj = |input| QueryProj {
        w,
        bias: None,
        input,
    };
    let mut err = |x, p: QueryProj, opt: &Attention| {
        projected_attention(&mut pb, x, &p, [kv, kv], opt)
            .unwrap_err()
            .to_string()
    };
    // More queries than the split kernel takes, or another kernel asked for.
    assert!(err(many, proj(QueryInput::AsIs), &opt).contains("split kernel"));
    let rows = Attention {
        kernel: Kernel::Rows,
        ..opt
    };
    assert!(err(x, proj(QueryInput::AsIs), &rows).contains("split kernel"));
    // A weight of another K, a bias, an added tensor or norm weights that do not fit.
    let narrow_w = QueryProj {
        w: narrow,
        ..proj(QueryInput::AsIs)
    };
    assert!(err(x, narrow_w, &opt).contains("need x [Nq, K] and w [N, K]"));
    let short_bias = QueryProj {
        bias: Some(short),
        ..proj(QueryInput::AsIs)
    };
    assert!(err(x, short_bias, &opt).contains("bias"));
    assert!(err(x, proj(QueryInput::Add(wide)), &opt).contains("added"));
    let norm = QueryInput::Norm {
        gamma: short,
        beta: short,
        eps: EPS,
    };
    assert!(err(x, proj(norm), &opt).contains("gamma"));
}
