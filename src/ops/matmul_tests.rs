//! Matmul and linear_planes against the CPU reference.

use super::*;
use crate::ops::rope::{eva02_tables, rope_ref};
use crate::testing::{
    assert_close, assert_same_bits, f32_gemm_variants, fast_gemm_variants, gpu, run_plan,
    run_plan_outputs, seed, Rng,
};

/// Records, runs and compares one matmul with the reference at relative L2 `rel`.
#[allow(clippy::too_many_arguments)]
fn check(
    v: Variant,
    sa: &[usize],
    sb: &[usize],
    trans_b: bool,
    bias: bool,
    act: Activation,
    res: bool,
    rel: f64,
    rng: &mut Rng,
) {
    let n = if trans_b {
        sb[sb.len() - 2]
    } else {
        sb[sb.len() - 1]
    };
    let k = sa[sa.len() - 1];
    let a = rng.tensor(sa, 1.0, DType::F16);
    // Weights scaled by 1/sqrt(K) as a trained layer's, so outputs are O(1).
    let w = rng.tensor(sb, 1.0 / (k as f32).sqrt(), DType::F16);
    let bt = rng.tensor(&[n], 0.5, DType::F16);
    let mut out_shape = sa.to_vec();
    *out_shape.last_mut().unwrap() = n;
    let r = rng.tensor(&out_shape, 1.0, DType::F16);
    let mut pb = PlanBuilder::new(gpu());
    let ai = pb.input("a", sa, DType::F16);
    let wi = pb.constant("w", &w, DType::F16);
    let bi = bias.then(|| pb.constant("bias", &bt, DType::F16));
    let ri = res.then(|| pb.input("res", &out_shape, DType::F16));
    let epilogue = Epilogue {
        bias: bi,
        act,
        residual: ri,
    };
    let c = matmul(
        &mut pb,
        ai,
        wi,
        &Matmul {
            trans_b,
            epilogue,
            out: None,
            variant: v,
            prologue: Prologue::None,
            out_norm: None,
        },
    )
    .unwrap();
    pb.keep(c);
    let plan = pb.finish().unwrap();
    let mut inputs = vec![(ai, &a)];
    if let Some(ri) = ri {
        inputs.push((ri, &r));
    }
    let got = run_plan(&plan, &inputs, c);
    let want = matmul_ref(&a, &w, trans_b, bias.then_some(&bt), act, res.then_some(&r));
    let what = format!("{v:?} {sa:?}@{sb:?} trans_b={trans_b} bias={bias} {act:?} res={res}");
    // max-abs: f16 output rounding of values up to ~6, plus accumulation order.
    assert_close(&what, &got, &want, rel, 2e-2);
}

// f16 output rounding (rel 2^-11 per element) dominates; f32 accumulation adds ~1e-6.
pub(super) const REL: f64 = 2e-3;

/// Every epilogue flag and activation at least once, on each (a, b, trans_b) shape.
fn check_epilogues(v: Variant, shapes: &[(&[usize], &[usize], bool)]) {
    let mut rng = Rng::new(seed());
    let epilogues = [
        (true, Activation::Gelu, true),
        (false, Activation::None, false),
        (true, Activation::Silu, false),
        (false, Activation::Relu, true),
    ];
    for (bias, act, res) in epilogues {
        for &(sa, sb, trans_b) in shapes {
            check(v, sa, sb, trans_b, bias, act, res, REL, &mut rng);
        }
    }
}

#[test]
fn plain_matches_reference_on_odd_shapes_with_every_epilogue() {
    check_epilogues(
        Variant::Plain,
        &[
            (&[37, 29], &[29, 53], false),
            (&[3, 19, 45], &[3, 31, 45], true),
        ],
    );
}

#[test]
fn tiled_and_coop_match_reference_on_odd_shapes_with_every_epilogue() {
    // M, N, K off every tile multiple (8, 16, 32, 64); the coop core where the adapter
    // has one. The last two read A and B four at a time (K = 36 and 44, N = 132 for
    // the B stored [K, N]) with M and N still off the tiles and B batched.
    for v in fast_gemm_variants() {
        check_epilogues(
            v,
            &[
                (&[67, 45], &[45, 130], false),
                (&[2, 65, 17], &[63, 17], true),
                (&[3, 5, 129], &[3, 129, 7], false),
                (&[2, 67, 36], &[2, 36, 132], false),
                (&[70, 44], &[61, 44], true),
            ],
        );
    }
}

#[test]
fn fast_cores_at_eva02_mlp_size_1025x768_by_768x2048() {
    // Acceptance: rel-L2 <= 2e-3 against the f32 reference.
    let mut rng = Rng::new(seed());
    for v in fast_gemm_variants() {
        check(
            v,
            &[1025, 768],
            &[2048, 768],
            true,
            true,
            Activation::None,
            false,
            2e-3,
            &mut rng,
        );
    }
}

#[test]
fn fast_cores_at_pixel_decoder_ffn_size_5376_tokens() {
    // 64x64 + 32x32 + 16x16 = 5376 tokens, width 256, FFN 1024 (ReLU).
    let mut rng = Rng::new(seed());
    for v in fast_gemm_variants() {
        check(
            v,
            &[5376, 256],
            &[1024, 256],
            true,
            true,
            Activation::Relu,
            false,
            REL,
            &mut rng,
        );
    }
}

#[test]
fn f32_outputs_and_f32_b_match_reference_at_the_decoder_einsum() {
    // The mask einsum [Q, C] @ [C, H*W] with f32 steps: a and b f16 or f32, f32 out,
    // at the real size (2 x 256 @ 256 x 16384) and an odd one, both variants.
    let mut rng = Rng::new(seed());
    let cases = [
        (DType::F16, DType::F16),
        (DType::F32, DType::F16),
        (DType::F16, DType::F32),
        (DType::F32, DType::F32),
    ];
    for (m, k, n) in [(2, 256, 16384), (3, 37, 101)] {
        for (ta, tb) in cases {
            for v in f32_gemm_variants() {
                let a = rng.tensor(&[m, k], 1.0, ta);
                let b = rng.tensor(&[k, n], 1.0 / (k as f32).sqrt(), tb);
                let mut pb = PlanBuilder::new(gpu());
                let ai = pb.input("a", &[m, k], ta);
                let bi = pb.input("b", &[k, n], tb);
                let opt = Matmul {
                    out: Some(DType::F32),
                    variant: v,
                    ..Default::default()
                };
                let c = matmul(&mut pb, ai, bi, &opt).unwrap();
                pb.keep(c);
                let plan = pb.finish().unwrap();
                let got = run_plan(&plan, &[(ai, &a), (bi, &b)], c);
                let want = matmul_ref(&a, &b, false, None, Activation::None, None);
                // f32 output: only the summation order differs; K <= 256 terms give
                // about sqrt(K) 2^-24 = 1e-6 relative, with room for cancellation.
                let what = format!("{v:?} [{m}, {k}] {ta:?} @ [{k}, {n}] {tb:?} -> f32");
                assert_close(&what, &got, &want, 1e-5, 1e-5);
            }
        }
    }
}

/// One [`linear_planes`] of `planes` layers [N, K] against the reference per plane,
/// with a tensor of dtype `add.0` added to `a` for the first `add.1` planes where
/// given.
#[allow(clippy::too_many_arguments)]
fn check_planes(
    v: Variant,
    m: usize,
    k: usize,
    n: usize,
    planes: usize,
    add: Option<(DType, usize)>,
    rng: &mut Rng,
) {
    let added = add.map_or(0, |(_, n)| n);
    let add = add.map(|(t, _)| t);
    let a = rng.tensor(&[m, k], 1.0, DType::F16);
    let pos = add.map(|t| rng.tensor(&[m, k], 1.0, t));
    let w = rng.tensor(&[planes, n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[planes, n], 0.5, DType::F16);
    let mut pb = PlanBuilder::new(gpu());
    let ai = pb.input("a", &[m, k], DType::F16);
    let pi = add.map(|t| pb.input("pos", &[m, k], t));
    let wi = pb.constant("w", &w, DType::F16);
    let bi = pb.constant("bias", &bias, DType::F16);
    let pro = pi.map_or(Prologue::None, |t| Prologue::Add(t, added));
    let outs = linear_planes(&mut pb, ai, pro, wi, Some(bi), DType::F16, v, None).unwrap();
    assert_eq!(
        pb.len(),
        1,
        "one dispatch for every plane (outputs are views)"
    );
    outs.iter().for_each(|&o| pb.keep(o));
    let plan = pb.finish().unwrap();
    plan.write(gpu(), ai, &a.data).unwrap();
    if let (Some(pi), Some(pos)) = (pi, &pos) {
        plan.write(gpu(), pi, &pos.data).unwrap();
    }
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    let sum = match &pos {
        Some(p) => HostTensor::new(
            &a.shape,
            a.data.iter().zip(&p.data).map(|(x, y)| x + y).collect(),
        ),
        None => a.clone(),
    };
    for (p, &o) in outs.iter().enumerate() {
        let wp = HostTensor::new(&[n, k], w.data[p * n * k..][..n * k].to_vec());
        let bp = HostTensor::new(&[n], bias.data[p * n..][..n].to_vec());
        let input = if p < added { &sum } else { &a };
        let want = matmul_ref(input, &wp, true, Some(&bp), Activation::None, None);
        let got = plan.read(gpu(), o).unwrap();
        // As the single matmul: f16 output rounding dominates (the sum is f32 on
        // both sides).
        let what = format!(
            "{v:?} plane {p} of {planes}: [{m}, {k}] (+ {add:?} below {added}) @ [{n}, {k}]^T"
        );
        assert_close(&what, &got, &want, REL, 2e-2);
    }
}

#[test]
fn linear_planes_match_one_matmul_per_plane() {
    // Odd M, N, K (off every tile and, at N = 45, off the binding alignment, so the
    // planes get padding rows), a position embedding of either dtype added to every
    // plane or to the first ones only (q and k of a self-attention, not v), and
    // EVA02's q, k, v: 1025 tokens, 3 x 768 x 768.
    let mut rng = Rng::new(seed());
    for v in std::iter::once(Variant::Plain).chain(fast_gemm_variants()) {
        check_planes(v, 67, 29, 45, 3, None, &mut rng);
        check_planes(v, 5, 64, 8, 2, Some((DType::F16, 2)), &mut rng);
        check_planes(v, 37, 40, 24, 1, Some((DType::F32, 1)), &mut rng);
        check_planes(v, 19, 37, 33, 3, Some((DType::F16, 2)), &mut rng);
        check_planes(v, 21, 64, 40, 2, Some((DType::F32, 1)), &mut rng);
    }
    for v in fast_gemm_variants() {
        check_planes(v, 1025, 768, 768, 3, None, &mut rng);
    }
}

/// Two Linear layers of `a` as one [`linear_planes`] over their weights concatenated
/// along N, the second reading `a + pos` ([`Prologue::AddFrom`] at the first's `cols.0`
/// columns), against the two as the pixel decoder ran them before (the first by
/// [`matmul`], the second a plane of its own with [`Prologue::Add`]) bit for bit, and
/// against the reference.
fn check_add_from(v: Variant, m: usize, k: usize, cols: (usize, usize), rng: &mut Rng) {
    let n = cols.0 + cols.1;
    let a = rng.tensor(&[m, k], 1.0, DType::F16);
    let pos = rng.tensor(&[m, k], 1.0, DType::F16);
    let w = rng.tensor(&[n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[n], 0.5, DType::F16);
    let part = |t: &HostTensor, rows: std::ops::Range<usize>, per: usize| {
        let d = t.data[rows.start * per..rows.end * per].to_vec();
        HostTensor::new(&[rows.len(), per], d)
    };
    let (wv, wr) = (part(&w, 0..cols.0, k), part(&w, cols.0..n, k));
    let bv = HostTensor::new(&[cols.0], bias.data[..cols.0].to_vec());
    let br = HostTensor::new(&[cols.1], bias.data[cols.0..].to_vec());
    let mut pb = PlanBuilder::new(gpu());
    let ai = pb.input("a", &[m, k], DType::F16);
    let pi = pb.input("pos", &[m, k], DType::F16);
    let plane = |pb: &mut PlanBuilder, t: &HostTensor| {
        pb.constant(
            "w",
            &HostTensor::new(&[1, t.shape[0], t.shape[1]], t.data.clone()),
            DType::F16,
        )
    };
    let bias_plane = |pb: &mut PlanBuilder, t: &HostTensor| {
        pb.constant(
            "b",
            &HostTensor::new(&[1, t.shape[0]], t.data.clone()),
            DType::F16,
        )
    };
    let (wi, bi) = (plane(&mut pb, &w), bias_plane(&mut pb, &bias));
    let pro = Prologue::AddFrom(pi, cols.0);
    let fused = linear_planes(&mut pb, ai, pro, wi, Some(bi), DType::F16, v, None).unwrap()[0];
    let (wvi, bvi) = (
        pb.constant("wv", &wv, DType::F16),
        pb.constant("bv", &bv, DType::F16),
    );
    let opt = Matmul {
        trans_b: true,
        epilogue: Epilogue {
            bias: Some(bvi),
            ..Default::default()
        },
        out: Some(DType::F16),
        variant: v,
        ..Default::default()
    };
    let value = matmul(&mut pb, ai, wvi, &opt).unwrap();
    let (wri, bri) = (plane(&mut pb, &wr), bias_plane(&mut pb, &br));
    let pro = Prologue::Add(pi, 1);
    let rest = linear_planes(&mut pb, ai, pro, wri, Some(bri), DType::F16, v, None).unwrap()[0];
    [fused, value, rest].iter().for_each(|&o| pb.keep(o));
    let plan = pb.finish().unwrap();
    let inputs = [(ai, &a), (pi, &pos)];
    let [fused, value, rest] = run_plan_outputs(&plan, &inputs, [fused, value, rest]);
    let columns = |t: &HostTensor, c: std::ops::Range<usize>| {
        let d = t
            .data
            .chunks(n)
            .flat_map(|r| r[c.clone()].to_vec())
            .collect();
        HostTensor::new(&[m, c.len()], d)
    };
    let what = format!(
        "{v:?}: [{m}, {k}] @ [{cols:?}, {k}]^T, pos from column {}",
        cols.0
    );
    // The same products in the same order on the same core: the same bits.
    assert_same_bits(
        &format!("{what}, the first layer"),
        &columns(&fused, 0..cols.0),
        &value,
    );
    assert_same_bits(
        &format!("{what}, the second"),
        &columns(&fused, cols.0..n),
        &rest,
    );
    let sum = HostTensor::new(
        &a.shape,
        a.data.iter().zip(&pos.data).map(|(x, y)| x + y).collect(),
    );
    let none = Activation::None;
    let want = [
        matmul_ref(&a, &wv, true, Some(&bv), none, None),
        matmul_ref(&sum, &wr, true, Some(&br), none, None),
    ];
    // As the single matmul: f16 output rounding dominates.
    assert_close(&what, &columns(&fused, 0..cols.0), &want[0], REL, 2e-2);
    assert_close(&what, &columns(&fused, cols.0..n), &want[1], REL, 2e-2);
}

#[test]
fn linear_planes_add_an_input_from_a_column_on() {
    // Odd M and K, a second layer of a partial block (45, 2 columns) or many (288, the
    // pixel decoder's offsets and logits), the first of one block or two; and the pixel
    // decoder's value_proj, sampling_offsets and attention_weights: 5376 tokens, K = 256,
    // 256 + 288 columns.
    let mut rng = Rng::new(seed());
    for v in std::iter::once(Variant::Plain).chain(fast_gemm_variants()) {
        check_add_from(v, 67, 29, (64, 45), &mut rng);
        check_add_from(v, 37, 40, (128, 2), &mut rng);
        check_add_from(v, 5, 64, (64, 288), &mut rng);
    }
    for v in fast_gemm_variants() {
        check_add_from(v, 5376, 256, (256, 288), &mut rng);
    }
}

#[test]
fn an_add_from_a_column_off_a_block_or_before_an_output_norm_is_refused() {
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[8, 16], DType::F16);
    let pos = pb.input("pos", &[8, 16], DType::F16);
    let w = pb.input("w", &[1, 96, 16], DType::F16);
    let pro = Prologue::AddFrom(pos, 32);
    let e = linear_planes(&mut pb, a, pro, w, None, DType::F16, Variant::Plain, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("column 32") && e.contains("multiple of 64"),
        "{e}"
    );
    let (g, b) = (
        pb.input("g", &[96], DType::F16),
        pb.input("b", &[96], DType::F16),
    );
    let w2 = pb.input("w2", &[96, 16], DType::F16);
    let opt = Matmul {
        trans_b: true,
        prologue: Prologue::AddFrom(pos, 64),
        out_norm: Some(OutNorm {
            gamma: g,
            beta: b,
            eps: 1e-5,
        }),
        ..Default::default()
    };
    let e = matmul(&mut pb, a, w2, &opt).unwrap_err().to_string();
    assert!(e.contains("output norm"), "{e}");
}

/// EVA02's q, k, v with RoPE in the epilogue: `m` tokens of `heads` x `head_dim`, the
/// first `rotated` planes rotated from token 1 on, against the reference matmul and
/// then the reference rotation per plane.
fn check_roped(v: Variant, m: usize, heads: usize, head_dim: usize, rotated: usize) {
    let mut rng = Rng::new(seed());
    let (n, k, planes) = (heads * head_dim, heads * head_dim, 3);
    let a = rng.tensor(&[m, k], 1.0, DType::F16);
    let w = rng.tensor(&[planes, n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let bias = rng.tensor(&[planes, n], 0.5, DType::F16);
    let grid = ((m - 1) as f64).sqrt() as usize;
    let (cos, sin) = eva02_tables(grid, head_dim, 16.0, 1e4).unwrap();
    let mut pb = PlanBuilder::new(gpu());
    let ai = pb.input("a", &[m, k], DType::F16);
    let wi = pb.constant("w", &w, DType::F16);
    let bi = pb.constant("bias", &bias, DType::F16);
    let (ci, si) = (
        pb.constant("cos", &cos, DType::F32),
        pb.constant("sin", &sin, DType::F32),
    );
    let rope = PlaneRope {
        cos: ci,
        sin: si,
        planes: rotated,
        start: 1,
        heads,
    };
    let none = Prologue::None;
    let outs = linear_planes(&mut pb, ai, none, wi, Some(bi), DType::F16, v, Some(rope)).unwrap();
    assert_eq!(pb.len(), 1, "the rotation is in the GEMM's dispatch");
    outs.iter().for_each(|&o| pb.keep(o));
    let plan = pb.finish().unwrap();
    plan.write(gpu(), ai, &a.data).unwrap();
    plan.poison(gpu());
    plan.run(gpu()).unwrap();
    for (p, &o) in outs.iter().enumerate() {
        let wp = HostTensor::new(&[n, k], w.data[p * n * k..][..n * k].to_vec());
        let bp = HostTensor::new(&[n], bias.data[p * n..][..n].to_vec());
        let mut want = matmul_ref(&a, &wp, true, Some(&bp), Activation::None, None);
        if p < rotated {
            want = rope_ref(&want, &cos, &sin, heads, 1);
        }
        let got = plan.read(gpu(), o).unwrap();
        // One f16 rounding of the rotated output (the reference rotates in f32);
        // the rotation's own f32 arithmetic adds ~1e-7.
        let what = format!("{v:?} RoPE plane {p} of {planes} ({rotated} rotated), {m} tokens");
        assert_close(&what, &got, &want, REL, 2e-2);
    }
}

#[test]
fn linear_planes_rotate_q_and_k_in_the_epilogue() {
    // A small grid (26 tokens: CLS + 5 x 5, 2 heads of 8; M and N off every tile) and
    // EVA02's (1025 tokens, 12 heads of 64), on every core that holds the partner
    // column; the plain core refuses.
    for v in fast_gemm_variants() {
        check_roped(v, 26, 2, 8, 2);
        check_roped(v, 1025, 12, 64, 2);
    }
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[26, 16], DType::F16);
    let w = pb.input("w", &[3, 16, 16], DType::F16);
    let t = pb.input("t", &[25, 8], DType::F32);
    let rope = PlaneRope {
        cos: t,
        sin: t,
        planes: 2,
        start: 1,
        heads: 2,
    };
    let e = linear_planes(
        &mut pb,
        a,
        Prologue::None,
        w,
        None,
        DType::F16,
        Variant::Plain,
        Some(rope),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("RoPE") && e.contains("Plain"), "{e}");
}

/// On every core that takes f32 operands, `linear_planes` of an f16 A gives the bits of
/// the same GEMM of A's f32 cast: what `Backend::linears_as` relies on to record no cast.
fn check_read_as_cast(v: Variant, (m, k, n, planes): (usize, usize, usize, usize), rng: &mut Rng) {
    use crate::ops::elementwise::{unary, Unary};
    let a = rng.tensor(&[m, k], 1.0, DType::F16);
    let w = rng.tensor(&[planes, n, k], 1.0 / (k as f32).sqrt(), DType::F16);
    let mut pb = PlanBuilder::new(gpu());
    let ai = pb.input("a", &[m, k], DType::F16);
    let wi = pb.constant("w", &w, DType::F16);
    let a32 = unary(&mut pb, ai, Unary::Cast, DType::F32).unwrap();
    let f32_out = DType::F32;
    let cast = linear_planes(&mut pb, a32, Prologue::None, wi, None, f32_out, v, None).unwrap();
    let read = linear_planes(&mut pb, ai, Prologue::None, wi, None, f32_out, v, None).unwrap();
    cast.iter().chain(&read).for_each(|&o| pb.keep(o));
    let plan = pb.finish().unwrap();
    plan.poison(gpu());
    plan.write(gpu(), ai, &a.data).unwrap();
    plan.run(gpu()).unwrap();
    for (p, (&c, &r)) in cast.iter().zip(&read).enumerate() {
        let what = format!("{v:?} plane {p}: [{m}, {k}] f16 @ [{n}, {k}]^T against its f32 cast");
        let (c, r) = (plan.read(gpu(), c).unwrap(), plan.read(gpu(), r).unwrap());
        assert_same_bits(&what, &r, &c);
    }
}

#[test]
fn linear_planes_read_an_f16_a_as_its_f32_cast() {
    // Odd shapes (off the tiles, the vec4 reads and the binding alignment) on every such
    // core; the context decoders' keys and values of their memory (1025 tokens of 256, the
    // k and v of three layers) on the tiled ones, which that GEMM takes.
    let mut rng = Rng::new(seed());
    for v in f32_gemm_variants() {
        check_read_as_cast(v, (77, 45, 33, 3), &mut rng);
        check_read_as_cast(v, (5, 12, 7, 1), &mut rng);
    }
    for v in crate::testing::tiled_gemm_variants() {
        check_read_as_cast(v, (1025, 256, 256, 6), &mut rng);
    }
}

#[test]
fn mismatched_inner_dims_are_an_error_naming_op_and_shapes() {
    let mut pb = PlanBuilder::new(gpu());
    let a = pb.input("a", &[4, 6], DType::F16);
    let b = pb.input("b", &[5, 3], DType::F16);
    let e = matmul(&mut pb, a, b, &Matmul::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("matmul:") && e.contains("[4, 6]") && e.contains("[5, 3]"),
        "{e}"
    );
    let bias = pb.input("bias", &[4], DType::F16);
    let b2 = pb.input("b2", &[6, 3], DType::F16);
    let opt = Matmul {
        epilogue: Epilogue {
            bias: Some(bias),
            ..Default::default()
        },
        ..Default::default()
    };
    let e = matmul(&mut pb, a, b2, &opt).unwrap_err().to_string();
    assert!(e.contains("bias [4]") && e.contains("[3]"), "{e}");
    assert_eq!(
        pb.len(),
        0,
        "no dispatch may be recorded for a rejected matmul"
    );
}
