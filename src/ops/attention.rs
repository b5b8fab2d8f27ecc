//! Fused multi-head attention with online softmax; the [Nq, Nk] scores never exist in
//! memory.
//!
//! - `q`: [Nq, heads * head_dim]; `k`, `v`: [Nk, heads * head_dim]; output like `q` (shape
//!   and dtype). q and k/v may differ in dtype (f16 or f32); the mask is f16 or f32.
//!   Head h is columns `h * head_dim ..`, as the projections write them.
//! - `mask` (optional): [Nq, Nk], a value > 0.5 hides the key, as PyTorch's boolean
//!   `attn_mask` (True = not allowed). A query whose keys are all hidden attends to every
//!   key: Mask2Former's rule for empty predicted masks.
//! - Three kernels: `Rows` (one query per invocation; many queries), `Split` (one query
//!   per workgroup, keys shared out; few queries against many keys, as the mask decoder's
//!   2 queries against 16384 keys) and `Coop` (flash attention on cooperative matrices,
//!   many queries, where the adapter has them).

use super::reduce_shader;
use super::rows::{dot, for_each_row};
use crate::error::{shape_err, Result};
use crate::gpu::coop::CoopShape;
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/attention.wgsl");
const COOP_SHADER: &str = include_str!("../../shaders/attention_coop.wgsl");

/// Largest head dimension the kernels hold in registers.
pub const MAX_HEAD_DIM: usize = 128;

/// Which attention kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Kernel {
    /// `Split` for at most [`SPLIT_MAX_QUERIES`] queries; else `Coop` where the adapter
    /// has cooperative matrices and a tile that divides the head dim; else `Rows`.
    #[default]
    Auto,
    Rows,
    Split,
    /// Flash attention on cooperative matrices (`shaders/attention_coop.wgsl`): CS
    /// queries per workgroup, keys and values streamed through workgroup memory as f16
    /// (f32 inputs are rounded there once).
    Coop(CoopShape),
}

/// Largest head dimension the cooperative kernel stages in workgroup memory.
pub const COOP_MAX_HEAD_DIM: usize = 64;

/// Whether the cooperative kernel covers this head dim with tile `c`.
fn coop_fits(c: CoopShape, head_dim: usize) -> bool {
    head_dim <= COOP_MAX_HEAD_DIM
        && head_dim.is_multiple_of(c.size as usize)
        && c.size <= 2 * c.subgroup
}

/// Up to this many queries, `Auto` picks the split kernel.
pub const SPLIT_MAX_QUERIES: usize = 16;

/// Options of [`attention`].
#[derive(Clone, Copy, Debug)]
pub struct Attention {
    pub heads: usize,
    /// Multiplies q . k; usually head_dim^-0.5.
    pub scale: f32,
    pub mask: Option<TensorId>,
    pub kernel: Kernel,
}

/// Element types of one attention: q and the output, k and v, the mask.
#[derive(Clone, Copy)]
struct Types {
    q: DType,
    kv: DType,
    mask: DType,
}

fn source(kernel: Kernel, head_dim: usize, has_mask: bool, t: Types) -> ShaderSource {
    let src = match kernel {
        Kernel::Split => ShaderSource::new("attention", "attn_split", &[reduce_shader(), SHADER]),
        Kernel::Coop(c) => c.define(ShaderSource::new(
            "attention",
            "attn_coop",
            &[reduce_shader(), SHADER, COOP_SHADER],
        )),
        _ => ShaderSource::new("attention", "attn_rows", &[reduce_shader(), SHADER]),
    };
    src.u32("HEAD_DIM", head_dim as u32)
        .bool("HAS_MASK", has_mask)
        .alias("TQ", t.q.wgsl())
        .alias("TKV", t.kv.wgsl())
        .alias("TM", t.mask.wgsl())
}

/// Every variant the model uses (head dims 16, 32, 64), for shader validation: f16
/// everywhere, and the f32 queries, keys and masks of the decoder's f32 steps.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut v = Vec::new();
    for kernel in [Kernel::Rows, Kernel::Split] {
        for hd in [16, 32, 48, 64, MAX_HEAD_DIM] {
            for mask in [false, true] {
                for q in ts {
                    for kv in ts {
                        for m in if mask { &ts[..] } else { &ts[..1] } {
                            let t = Types { q, kv, mask: *m };
                            v.push(source(kernel, hd, mask, t));
                        }
                    }
                }
            }
        }
    }
    // Cooperative (q, k, v of either dtype, staged as f16), at lavapipe's and NVIDIA's
    // shapes.
    for c in [
        CoopShape {
            size: 8,
            subgroup: 8,
        },
        CoopShape {
            size: 16,
            subgroup: 32,
        },
    ] {
        for hd in [16, 32, 64] {
            for mask in [false, true] {
                for t in [DType::F16, DType::F32] {
                    if coop_fits(c, hd) {
                        let t = Types {
                            q: t,
                            kv: t,
                            mask: DType::F16,
                        };
                        v.push(source(Kernel::Coop(c), hd, mask, t));
                    }
                }
            }
        }
    }
    v
}

/// Records `softmax(q k^T * scale, mask) v` for every head. See the module doc.
pub fn attention(
    pb: &mut PlanBuilder,
    q: TensorId,
    k: TensorId,
    v: TensorId,
    opt: &Attention,
) -> Result<TensorId> {
    let (sq, sk, sv) = (
        pb.shape(q).to_vec(),
        pb.shape(k).to_vec(),
        pb.shape(v).to_vec(),
    );
    let h = opt.heads;
    let bad = |d: String| {
        shape_err(
            "attention",
            format!("q {sq:?}, k {sk:?}, v {sv:?}, {h} heads: {d}"),
        )
    };
    if sq.len() != 2 || sk.len() != 2 || sv != sk || sq[1] != sk[1] || h == 0 || sq[1] % h != 0 {
        return Err(bad(
            "need q [Nq, heads*head_dim] and k, v [Nk, heads*head_dim]".into(),
        ));
    }
    let head_dim = sq[1] / h;
    if head_dim > MAX_HEAD_DIM || !head_dim.is_multiple_of(4) || sk[0] == 0 || sq[0] == 0 {
        return Err(bad(format!(
            "head_dim {head_dim} must be a multiple of 4 up to {MAX_HEAD_DIM}, and Nq, Nk nonzero"
        )));
    }
    let (tq, tkv) = (pb.dtype(q), pb.dtype(k));
    if pb.dtype(v) != tkv {
        return Err(bad("k and v must share a dtype".into()));
    }
    if let Some(m) = opt.mask {
        if pb.shape(m) != [sq[0], sk[0]] {
            return Err(bad(format!(
                "mask {:?} must be [{}, {}]",
                pb.shape(m),
                sq[0],
                sk[0]
            )));
        }
    }
    let kernel = match opt.kernel {
        Kernel::Auto if sq[0] <= SPLIT_MAX_QUERIES => Kernel::Split,
        Kernel::Auto => match pb.ctx().coop {
            Some(c) if coop_fits(c, head_dim) => Kernel::Coop(c),
            _ => Kernel::Rows,
        },
        Kernel::Coop(c) if !coop_fits(c, head_dim) => {
            return Err(bad(format!(
                "the cooperative kernel needs head_dim a multiple of {} up to {COOP_MAX_HEAD_DIM}",
                c.size
            )))
        }
        k => k,
    };
    let label = format!(
        "attention({}, {}, {})",
        pb.short(q),
        pb.short(k),
        pb.short(v)
    );
    let o = pb.temp(&label, &sq, tq);
    let types = Types {
        q: tq,
        kv: tkv,
        mask: opt.mask.map_or(DType::F16, |m| pb.dtype(m)),
    };
    let src = source(kernel, head_dim, opt.mask.is_some(), types);
    let params = vec![sq[0] as u32, sk[0] as u32, h as u32, opt.scale.to_bits()];
    let binds = vec![
        Bind::Params(params),
        Bind::Read(q),
        Bind::Read(k),
        Bind::Read(v),
        opt.mask.map_or(Bind::Unused, Bind::Read),
        Bind::Write(o),
    ];
    let groups = match kernel {
        Kernel::Split => [sq[0] as u32, h as u32, 1],
        Kernel::Coop(c) => [sq[0].div_ceil(c.size as usize) as u32, h as u32, 1],
        _ => [sq[0].div_ceil(64) as u32, h as u32, 1],
    };
    pb.dispatch(&label, src, binds, groups)?;
    // q . k and p . v over every head, hidden keys included.
    pb.count_flops(4 * sq[0] * sk[0] * sq[1]);
    Ok(o)
}

/// CPU reference of [`attention`]: scores, mask (with the fully-masked-row rule),
/// softmax and weighted sum, one query at a time.
pub fn attention_ref(
    q: &HostTensor,
    k: &HostTensor,
    v: &HostTensor,
    heads: usize,
    scale: f32,
    mask: Option<&HostTensor>,
) -> HostTensor {
    let (nq, nk, width) = (q.shape[0], k.shape[0], q.shape[1]);
    let hd = width / heads;
    let mut o = vec![0f32; nq * width];
    for_each_row(&mut o, width, |i, out| {
        let hidden = |j: usize| mask.is_some_and(|m| m.data[i * nk + j] > 0.5);
        let row_masked = (0..nk).any(|j| !hidden(j));
        let mut scores = vec![0f32; nk];
        for h in 0..heads {
            let qi = &q.data[i * width + h * hd..][..hd];
            for (j, s) in scores.iter_mut().enumerate() {
                let kj = &k.data[j * width + h * hd..][..hd];
                *s = if row_masked && hidden(j) {
                    f32::NEG_INFINITY
                } else {
                    dot(qi, kj) * scale
                };
            }
            let m = scores.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = scores.iter().map(|s| (s - m).exp()).collect();
            let sum: f32 = e.iter().sum();
            let acc = &mut out[h * hd..][..hd];
            for (j, &ej) in e.iter().enumerate() {
                for (a, &vv) in acc.iter_mut().zip(&v.data[j * width + h * hd..][..hd]) {
                    *a += ej * vv;
                }
            }
            acc.iter_mut().for_each(|a| *a /= sum);
        }
    });
    HostTensor::new(&q.shape, o)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::GpuContext;
    use crate::testing::{assert_close, gpu, run_plan_on, seed, Rng};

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

    /// One attention with inputs of `t` (values f16-exact where stored as f16) against
    /// the reference.
    fn check_types(ctx: &GpuContext, c: &Case, mask: bool, t: Types, rng: &mut Rng) -> HostTensor {
        let width = c.heads * c.head_dim;
        let q = rng.tensor(&[c.nq, width], 1.0, t.q);
        let k = rng.tensor(&[c.nk, width], 1.0, t.kv);
        let v = rng.tensor(&[c.nk, width], 1.0, t.kv);
        let m = mask.then(|| random_mask(c.nq, c.nk, rng));
        let mut pb = PlanBuilder::new(ctx);
        let (qi, ki, vi) = (
            pb.input("q", &q.shape, t.q),
            pb.input("k", &k.shape, t.kv),
            pb.input("v", &v.shape, t.kv),
        );
        let mi = m.as_ref().map(|m| pb.input("mask", &m.shape, t.mask));
        let scale = (c.head_dim as f32).powf(-0.5);
        let o = attention(
            &mut pb,
            qi,
            ki,
            vi,
            &Attention {
                heads: c.heads,
                scale,
                mask: mi,
                kernel: c.kernel,
            },
        )
        .unwrap();
        pb.keep(o);
        let plan = pb.finish().unwrap();
        let mut inputs = vec![(qi, &q), (ki, &k), (vi, &v)];
        if let (Some(mi), Some(m)) = (mi, m.as_ref()) {
            inputs.push((mi, m));
        }
        let got = run_plan_on(ctx, &plan, &inputs, o);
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
        for kernel in kernels() {
            for (nq, nk, heads, head_dim) in [(5, 100, 2, 32), (2, 4096, 8, 32)] {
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

    /// Every kernel the shared context can run: rows, split, and coop where it has one.
    fn kernels() -> Vec<Kernel> {
        let mut k = vec![Kernel::Rows, Kernel::Split];
        k.extend(gpu().coop.map(Kernel::Coop));
        k
    }

    #[test]
    fn every_kernel_matches_reference_on_odd_shapes_with_masks() {
        // Token counts off every tile (8, 16, 32 keys a block), fully masked rows included.
        let mut rng = Rng::new(seed());
        for kernel in kernels() {
            for (nq, nk, heads, head_dim) in [
                (70, 45, 3, 16),
                (5, 100, 2, 32),
                (1, 1, 1, 64),
                (3, 600, 1, 48),
            ] {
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
        // its own, so its largest-buffer counter sees only this plan.
        let ctx = GpuContext::new().unwrap();
        let mut rng = Rng::new(seed());
        let n = 1025;
        check(
            &ctx,
            &Case {
                nq: n,
                nk: n,
                heads: 12,
                head_dim: 64,
                kernel: Kernel::Auto,
            },
            false,
            &mut rng,
        );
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
    fn fully_masked_rows_attend_everywhere() {
        // A mask hiding every key must give exactly the unmasked result.
        let mut rng = Rng::new(seed());
        for kernel in kernels() {
            let (nq, nk, width) = (3, 40, 32);
            let q = rng.tensor(&[nq, width], 1.0, DType::F16);
            let k = rng.tensor(&[nk, width], 1.0, DType::F16);
            let v = rng.tensor(&[nk, width], 1.0, DType::F16);
            let all = HostTensor::new(&[nq, nk], vec![1.0; nq * nk]);
            let run = |mask: bool| {
                let mut pb = PlanBuilder::new(gpu());
                let (qi, ki, vi) = (
                    pb.input("q", &[nq, width], DType::F16),
                    pb.input("k", &[nk, width], DType::F16),
                    pb.input("v", &[nk, width], DType::F16),
                );
                let mi = mask.then(|| pb.input("mask", &[nq, nk], DType::F16));
                let o = attention(
                    &mut pb,
                    qi,
                    ki,
                    vi,
                    &Attention {
                        heads: 2,
                        scale: 0.25,
                        mask: mi,
                        kernel,
                    },
                )
                .unwrap();
                pb.keep(o);
                let plan = pb.finish().unwrap();
                let mut inputs = vec![(qi, &q), (ki, &k), (vi, &v)];
                if let Some(mi) = mi {
                    inputs.push((mi, &all));
                }
                run_plan_on(gpu(), &plan, &inputs, o)
            };
            assert_eq!(run(true).data, run(false).data, "{kernel:?}");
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
    }
}
