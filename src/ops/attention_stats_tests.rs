//! The attention kernels' row statistics ([`attention_with_stats`]) and a GEMM that
//! normalises the output from them ([`crate::ops::matmul::RowNorm::partials`]), against
//! the references: EVA02's inner_attn_ln in front of its projection.

use super::*;
use crate::ops::activation::Activation;
use crate::ops::gemm::Variant;
use crate::ops::layer_norm::layer_norm_ref;
use crate::ops::matmul::{matmul, matmul_ref, Matmul, Prologue, RowNorm};
use crate::testing::{assert_close, gpu, norm_weights, seed, tile_stats, Rng};

/// The kernels that write statistics here: rows, tiled (and its broadcast form where
/// subgroups are 8 wide) and coop where the adapter has it.
fn kernels() -> Vec<Kernel> {
    let pb = PlanBuilder::new(gpu());
    let mut k = vec![Kernel::Rows, Kernel::Tiled, Kernel::TiledBroadcast];
    k.extend(gpu().coop.map(Kernel::Coop));
    k.retain(|&k| stats_fit(&pb, k, (1025, 1025), STATS_HEAD_DIM));
    k
}

/// Attention of `nq` queries against `nk` keys in `heads` heads of 64 with `kernel`, its
/// inputs and output of dtype `t`, writing statistics; then the LayerNorm of the output
/// from them into a Linear layer to 40 columns (f32, tiled core). Checks the output, the
/// statistics against the output as read back, and the layer against the reference norm
/// and matmul of that output.
fn check(kernel: Kernel, (nq, nk, heads): (usize, usize, usize), t: DType) {
    let mut rng = Rng::new(seed());
    let width = heads * STATS_HEAD_DIM;
    let (q, k, v) = (
        rng.tensor(&[nq, width], 1.0, t),
        rng.tensor(&[nk, width], 1.0, t),
        // Values off zero mean (an offset of 2), so that the means matter.
        HostTensor::new(
            &[nk, width],
            t.round(
                &rng.tensor(&[nk, width], 1.0, t)
                    .data
                    .iter()
                    .map(|x| x + 2.0)
                    .collect::<Vec<_>>(),
            ),
        ),
    );
    let (gamma, beta) = norm_weights(&mut rng, width);
    let w = rng.tensor(&[40, width], 1.0 / (width as f32).sqrt(), DType::F16);
    let (scale, eps) = ((STATS_HEAD_DIM as f32).powf(-0.5), 1e-6);

    let mut pb = PlanBuilder::new(gpu());
    let (qi, ki, vi) = (
        pb.input("q", &q.shape, t),
        pb.input("k", &k.shape, t),
        pb.input("v", &v.shape, t),
    );
    let opt = Attention {
        heads,
        scale,
        mask: None,
        kernel,
    };
    let (o, stats) = attention_with_stats(&mut pb, qi, ki, vi, &opt).unwrap();
    let prologue = Prologue::Norm(RowNorm {
        gamma: pb.constant("gamma", &gamma, DType::F16),
        beta: pb.constant("beta", &beta, DType::F16),
        eps,
        gate: None,
        partials: Some(stats),
    });
    let mm = Matmul {
        trans_b: true,
        out: Some(DType::F32),
        variant: Variant::Tiled,
        prologue,
        ..Default::default()
    };
    let wi = pb.constant("w", &w, DType::F16);
    let y = matmul(&mut pb, o, wi, &mm).unwrap();
    assert_eq!(
        pb.len(),
        2,
        "no dispatch between the attention and the GEMM"
    );
    for id in [o, stats, y] {
        pb.keep(id);
    }
    let plan = pb.finish().unwrap();
    for (id, h) in [(qi, &q), (ki, &k), (vi, &v)] {
        plan.write(gpu(), id, &h.data).unwrap();
    }
    plan.poison(gpu());
    plan.run(gpu()).unwrap();

    let what = format!("{kernel:?} attention {nq}q x {nk}k, {heads} heads, {t:?}");
    // The output: the bounds of attention_tests::check_types.
    let got_o = plan.read(gpu(), o).unwrap();
    let want_o = attention_ref(&q, &k, &v, heads, scale, None);
    let (rel, abs) = match (t, kernel) {
        (DType::F16, _) | (_, Kernel::Coop(_)) => (2e-3, 1e-2),
        _ => (1e-5, 1e-5),
    };
    assert_close(&format!("{what}: output"), &got_o, &want_o, rel, abs);
    // The statistics of the output as written: f32 sums of 64 terms in another order
    // than the f64 reference's, a few 1e-7 relative of the values (about 2, so M2 of 64
    // squared deviations well under 64).
    let got_s = plan.read(gpu(), stats).unwrap();
    let s_what = format!("{what}: statistics");
    assert_close(&s_what, &got_s, &tile_stats(&got_o), 1e-5, 1e-4);
    // The norm of that output, then the layer: f32 throughout on the tiled core, as
    // matmul_stats_tests' chain.
    let h = layer_norm_ref(&got_o, &gamma, &beta, eps);
    let want_y = matmul_ref(&h, &w, true, None, Activation::None, None);
    let got_y = plan.read(gpu(), y).unwrap();
    assert_close(
        &format!("{what}: normed layer"),
        &got_y,
        &want_y,
        1e-5,
        1e-4,
    );
}

#[test]
fn statistics_and_a_norm_from_them_match_the_references_at_eva02s_shape() {
    // 1025 tokens in 12 heads of 64: 17 workgroups of 64 queries, the last of one.
    for kernel in kernels() {
        check(kernel, (1025, 1025, 12), DType::F16);
    }
}

#[test]
fn statistics_match_the_references_at_odd_shapes() {
    // 70 queries (a workgroup and 6 rows), 45 keys (off every key tile), 2 heads; and 17
    // queries, one past the split kernel's bound.
    for kernel in kernels() {
        for t in [DType::F32, DType::F16] {
            check(kernel, (70, 45, 2), t);
        }
        check(kernel, (17, 300, 1), DType::F16);
    }
}

#[test]
fn statistics_are_refused_where_no_kernel_writes_them() {
    let mut pb = PlanBuilder::new(gpu());
    let q32 = pb.input("q32", &[70, 64], DType::F16);
    let q64 = pb.input("q64", &[4, 128], DType::F16);
    let opt = |heads, kernel| Attention {
        heads,
        scale: 0.1,
        mask: None,
        kernel,
    };
    // Head dim 32; and the split kernel (which Auto picks for 4 queries).
    for (q, o) in [(q32, opt(2, Kernel::Rows)), (q64, opt(2, Kernel::Auto))] {
        let e = attention_with_stats(&mut pb, q, q, q, &o)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("attention:") && e.contains("statistics need"),
            "{e}"
        );
    }
    assert_eq!(pb.len(), 0);
}
