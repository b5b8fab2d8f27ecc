//! Attention kernels against the CPU reference.

use super::*;
use crate::gpu::GpuContext;
use crate::testing::{assert_close, assert_same_bits, gpu, run_plan_on, seed, Rng};

struct Case {
    nq: usize,
    nk: usize,
    heads: usize,
    head_dim: usize,
    kernel: Kernel,
}

/// A mask hiding about 70% of keys, with row 0 fully hidden and row 1 open at one key.
fn random_mask(nq: usize, nk: usize, rng: &mut Rng) -> HostTensor {
    let mut m: Vec<f32> = (0..nq * nk)
        .map(|_| if rng.uniform() < 0.7 { 1.0 } else { 0.0 })
        .collect();
    m[..nk].iter_mut().for_each(|x| *x = 1.0);
    if nq > 1 {
        m[nk..2 * nk].iter_mut().for_each(|x| *x = 1.0);
        m[nk + rng.below(nk)] = 0.0;
    }
    HostTensor::new(&[nq, nk], m)
}

const F16: Types = Types {
    q: DType::F16,
    kv: DType::F16,
    mask: DType::F16,
};

fn check(ctx: &GpuContext, c: &Case, mask: bool, rng: &mut Rng) -> HostTensor {
    check_types(ctx, c, mask, F16, rng)
}

/// Runs one attention of `opt` (its mask taken from `mask`) with inputs uploaded as `t`
/// on `ctx`, and reads the output back.
fn run_attention(
    ctx: &GpuContext,
    (q, k, v): (&HostTensor, &HostTensor, &HostTensor),
    mask: Option<&HostTensor>,
    t: Types,
    opt: &Attention,
) -> HostTensor {
    let mut pb = PlanBuilder::new(ctx);
    let (qi, ki, vi) = (
        pb.input("q", &q.shape, t.q),
        pb.input("k", &k.shape, t.kv),
        pb.input("v", &v.shape, t.kv),
    );
    let mi = mask.map(|m| pb.input("mask", &m.shape, t.mask));
    let opt = Attention { mask: mi, ..*opt };
    let o = attention(&mut pb, qi, ki, vi, &opt).unwrap();
    pb.keep(o);
    let plan = pb.finish().unwrap();
    let mut inputs = vec![(qi, q), (ki, k), (vi, v)];
    if let (Some(mi), Some(m)) = (mi, mask) {
        inputs.push((mi, m));
    }
    run_plan_on(ctx, &plan, &inputs, o)
}

/// One attention with inputs of `t` (values f16-exact where stored as f16) against
/// the reference.
fn check_types(ctx: &GpuContext, c: &Case, mask: bool, t: Types, rng: &mut Rng) -> HostTensor {
    let width = c.heads * c.head_dim;
    let q = rng.tensor(&[c.nq, width], 1.0, t.q);
    let k = rng.tensor(&[c.nk, width], 1.0, t.kv);
    let v = rng.tensor(&[c.nk, width], 1.0, t.kv);
    let m = mask.then(|| random_mask(c.nq, c.nk, rng));
    let scale = (c.head_dim as f32).powf(-0.5);
    let opt = Attention {
        heads: c.heads,
        scale,
        mask: None,
        kernel: c.kernel,
    };
    let got = run_attention(ctx, (&q, &k, &v), m.as_ref(), t, &opt);
    let want = attention_ref(&q, &k, &v, c.heads, scale, m.as_ref());
    let what = format!(
        "{:?} attention {}q x {}k, {}x{} mask={mask}, q {:?}, kv {:?}",
        c.kernel, c.nq, c.nk, c.heads, c.head_dim, t.q, t.kv
    );
    if t.q == DType::F16 || matches!(c.kernel, Kernel::Coop(_)) {
        // Outputs are convex combinations of f16 values: f16 rounding of O(1) results
        // (the coop kernel also rounds q * scale, f32 inputs and the weights P to
        // f16: 2^-12 relative each, well inside).
        assert_close(&what, &got, &want, 2e-3, 1e-2);
    } else {
        // f32 output: the kernel's f32 exp and summation order against the
        // reference's, over up to a few thousand keys.
        assert_close(&what, &got, &want, 1e-5, 1e-5);
    }
    got
}

#[test]
fn f32_queries_and_masks_match_reference() {
    // The decoder's f32 query path: f32 q against f16 or f32 keys, masks of either
    // type, at odd shapes and the decoder's 2 queries x 4096 keys, 8 heads x 32.
    let mut rng = Rng::new(seed());
    for (nq, nk, heads, head_dim) in [(5, 100, 2, 32), (2, 4096, 8, 32)] {
        for kernel in kernels(head_dim) {
            for kv in [DType::F16, DType::F32] {
                for mask in [DType::F16, DType::F32] {
                    let c = Case {
                        nq,
                        nk,
                        heads,
                        head_dim,
                        kernel,
                    };
                    let t = Types {
                        q: DType::F32,
                        kv,
                        mask,
                    };
                    check_types(gpu(), &c, true, t, &mut rng);
                }
            }
        }
    }
}

/// Every kernel the shared context can run at this head dim: rows, split, tiled where it
/// covers it (and its broadcast form where subgroups are 8 wide) and coop where the
/// adapter has it.
fn kernels(head_dim: usize) -> Vec<Kernel> {
    let mut k = vec![Kernel::Rows, Kernel::Split];
    if tiled_fits(&PlanBuilder::new(gpu()), head_dim) {
        k.push(Kernel::Tiled);
        if crate::ops::gemm::shares_rows8(gpu()) {
            k.push(Kernel::TiledBroadcast);
        }
    }
    k.extend(gpu().coop.map(Kernel::Coop));
    k
}

#[test]
fn every_kernel_matches_reference_on_odd_shapes_with_masks() {
    // Token counts off every tile (8, 16, 32 keys a block; 64 queries a workgroup),
    // fully masked rows included.
    let mut rng = Rng::new(seed());
    for (nq, nk, heads, head_dim) in [
        (70, 45, 3, 16),
        (5, 100, 2, 32),
        (1, 1, 1, 64),
        (3, 600, 1, 48),
        (70, 45, 3, 32),
        (130, 100, 2, 64),
    ] {
        for kernel in kernels(head_dim) {
            for mask in [false, true] {
                check(
                    gpu(),
                    &Case {
                        nq,
                        nk,
                        heads,
                        head_dim,
                        kernel,
                    },
                    mask,
                    &mut rng,
                );
            }
        }
    }
}

#[test]
fn eva02_self_attention_1025_tokens_12_heads_allocates_no_nxn_buffer() {
    // Acceptance: rel-L2 <= 2e-3; and no buffer of N x N elements exists. A context of
    // its own, so its largest-buffer counter sees only these plans. Every kernel made for
    // many queries (split is for few).
    let ctx = GpuContext::new().unwrap();
    let mut rng = Rng::new(seed());
    let n = 1025;
    for kernel in kernels(64).into_iter().filter(|k| *k != Kernel::Split) {
        check(
            &ctx,
            &Case {
                nq: n,
                nk: n,
                heads: 12,
                head_dim: 64,
                kernel,
            },
            false,
            &mut rng,
        );
    }
    let nxn_bytes = (n * n * DType::F16.size()) as u64;
    assert!(
        ctx.largest_buffer() < nxn_bytes,
        "largest buffer {} B is not below one N x N f16 matrix ({nxn_bytes} B)",
        ctx.largest_buffer()
    );
}

#[test]
fn mask_decoder_2_queries_against_16384_keys() {
    // Masked cross-attention at the 128x128 level: 8 heads x 32.
    let mut rng = Rng::new(seed());
    for mask in [false, true] {
        check(
            gpu(),
            &Case {
                nq: 2,
                nk: 16384,
                heads: 8,
                head_dim: 32,
                kernel: Kernel::Auto,
            },
            mask,
            &mut rng,
        );
    }
}

#[test]
fn pixel_decoder_5376_queries_against_2_keys_take_rows() {
    // The pixel decoder's cross-attention to the text: 8 heads x 32, 2 keys. Auto takes
    // the rows kernel for so few keys on every adapter (ROWS_MAX_KEYS); past that the
    // key count decides nothing. The output matches the reference with and without a mask.
    let pb = PlanBuilder::new(gpu());
    let auto = |nq, nk| pick(&pb, Kernel::Auto, (nq, nk), 32);
    assert_eq!(auto(5376, ROWS_MAX_KEYS), Ok(Kernel::Rows));
    assert_eq!(auto(5376, ROWS_MAX_KEYS + 1), auto(5376, 1025));
    assert_eq!(auto(SPLIT_MAX_QUERIES, 2), Ok(Kernel::Split));
    let mut rng = Rng::new(seed());
    for mask in [false, true] {
        check(
            gpu(),
            &Case {
                nq: 5376,
                nk: 2,
                heads: 8,
                head_dim: 32,
                kernel: Kernel::Auto,
            },
            mask,
            &mut rng,
        );
    }
}

#[test]
fn fully_masked_rows_attend_everywhere() {
    // A mask hiding every key must give exactly the unmasked result.
    let mut rng = Rng::new(seed());
    let (nq, nk, width, heads) = (3, 40, 64, 2);
    for kernel in kernels(width / heads) {
        let q = rng.tensor(&[nq, width], 1.0, DType::F16);
        let k = rng.tensor(&[nk, width], 1.0, DType::F16);
        let v = rng.tensor(&[nk, width], 1.0, DType::F16);
        let all = HostTensor::new(&[nq, nk], vec![1.0; nq * nk]);
        let run = |mask: bool| {
            let opt = Attention {
                heads,
                scale: 0.25,
                mask: None,
                kernel,
            };
            let mask = mask.then_some(&all);
            run_attention(gpu(), (&q, &k, &v), mask, F16, &opt)
        };
        assert_eq!(run(true).data, run(false).data, "{kernel:?}");
    }
}

#[test]
fn broadcast_tiled_gives_the_tiled_bits() {
    // The broadcast kernel shares Q and P reads and takes each tile's row maxima across
    // the row's subgroup instead of through workgroup memory: the same values in another
    // order of exact operations (loads, max), so the outputs must not differ in a bit.
    // Masks, hidden rows, keys off the 32-key tile and queries off the 64-query block.
    if !crate::ops::gemm::shares_rows8(gpu()) {
        eprintln!("skipped: subgroups are not 8 wide here, so no broadcast kernel");
        return;
    }
    let mut rng = Rng::new(seed());
    for (nq, nk, heads, head_dim) in [(70, 45, 3, 32), (130, 100, 2, 64), (65, 97, 1, 64)] {
        let width = heads * head_dim;
        let q = rng.tensor(&[nq, width], 1.0, DType::F16);
        let k = rng.tensor(&[nk, width], 1.0, DType::F16);
        let v = rng.tensor(&[nk, width], 1.0, DType::F16);
        for mask in [None, Some(random_mask(nq, nk, &mut rng))] {
            let run = |kernel| {
                let opt = Attention {
                    heads,
                    scale: (head_dim as f32).powf(-0.5),
                    mask: None,
                    kernel,
                };
                run_attention(gpu(), (&q, &k, &v), mask.as_ref(), F16, &opt)
            };
            let what = format!("{nq}q x {nk}k, {heads}x{head_dim}, mask {}", mask.is_some());
            assert_same_bits(&what, &run(Kernel::TiledBroadcast), &run(Kernel::Tiled));
        }
    }
}

#[test]
fn bad_shapes_are_errors_naming_the_op() {
    let mut pb = PlanBuilder::new(gpu());
    let q = pb.input("q", &[4, 64], DType::F16);
    let k = pb.input("k", &[9, 48], DType::F16);
    let opt = Attention {
        heads: 2,
        scale: 1.0,
        mask: None,
        kernel: Kernel::Auto,
    };
    let e = attention(&mut pb, q, k, k, &opt).unwrap_err().to_string();
    assert!(
        e.starts_with("attention:") && e.contains("[4, 64]") && e.contains("[9, 48]"),
        "{e}"
    );
    let k = pb.input("k2", &[9, 64], DType::F16);
    let m = pb.input("m", &[4, 8], DType::F16);
    let e = attention(
        &mut pb,
        q,
        k,
        k,
        &Attention {
            mask: Some(m),
            ..opt
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("mask [4, 8] must be [4, 9]"), "{e}");
    // The tiled kernel asked for at a head dim it does not cover (2 heads of 32 are fine
    // where the adapter has the workgroup memory).
    let tiled = |heads| Attention {
        heads,
        kernel: Kernel::Tiled,
        ..opt
    };
    let e = attention(&mut pb, q, k, k, &tiled(4))
        .unwrap_err()
        .to_string();
    assert!(e.contains("covers head_dim 32 and 64 only"), "{e}");
    assert_eq!(
        attention(&mut pb, q, k, k, &tiled(2)).is_ok(),
        tiled_fits(&pb, 32)
    );
}
