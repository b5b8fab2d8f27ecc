//! Matmul: `C = act((A + A2) @ B + bias) + R`, f16 (or f32) in and out, f32
//! accumulation; A2 (optional, A's shape, f16 or f32) is added as the GEMM reads A.
//!
//! - `a`: [..., M, K]; the leading dims are the batch.
//! - `b`: [K, N] shared by every batch, or [batch, K, N]; with `trans_b`, [N, K] or
//!   [batch, N, K] (PyTorch's Linear weight layout).
//! - `bias`: [N]. `residual`: the output's shape. Output: [..., M, N].

use super::activation::Activation;
use super::gemm::{self, Epilogue, Variant};
use super::rows::{dot, for_each_row};
use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{numel, DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/matmul.wgsl");
/// The epilogue's rotation ([`PlaneRope`]), or none: one of these follows [`SHADER`].
const ROPE: &str = include_str!("../../shaders/matmul_rope.wgsl");
const NO_ROPE: &str = include_str!("../../shaders/matmul_no_rope.wgsl");

/// Options of [`matmul`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Matmul {
    /// `b` is stored [N, K].
    pub trans_b: bool,
    pub epilogue: Epilogue,
    /// Output dtype; `None` keeps `a`'s.
    pub out: Option<DType>,
    pub variant: Variant,
    /// Added to `a` as it is read (a position embedding on the queries): `a`'s shape.
    pub a_add: Option<TensorId>,
}

/// EVA02's rotary embedding in [`linear_planes`]' epilogue (`shaders/matmul_rope.wgsl`,
/// with its two tables as bindings 9 and 10; other matmuls declare neither), as
/// [`super::rope::rope`] applies it: planes `0..planes` rotate their rows
/// `start..start + count`, `cos` and `sin` [count, head_dim] f32.
#[derive(Clone, Copy, Debug)]
pub struct PlaneRope {
    pub cos: TensorId,
    pub sin: TensorId,
    pub planes: usize,
    pub start: usize,
    pub heads: usize,
}

/// Whether [`linear_planes`] can rotate in its epilogue on core `v`: it needs each
/// column's partner, which the tiled and cooperative cores hold and the plain one does
/// not, and two more storage buffers than the GEMM's eight.
pub fn rope_fits(ctx: &crate::gpu::GpuContext, v: Variant) -> bool {
    v != Variant::Plain && ctx.limits.max_storage_buffers_per_shader_stage >= 10
}

/// `add`: the dtype of the tensor added to A, if any; `vec4`: whether A and B are read
/// four at a time ([`gemm::reads_vec4`]); `rope`: [`PlaneRope`] in the epilogue.
fn source(
    v: Variant,
    trans_b: bool,
    add: Option<DType>,
    (ta, tb, ty): (DType, DType, DType),
    vec4: (bool, bool),
    rope: bool,
) -> ShaderSource {
    v.source("matmul", SHADER)
        .part(if rope { ROPE } else { NO_ROPE })
        .bool("TRANS_B", trans_b)
        .bool("VEC_A", vec4.0)
        .bool("VEC_B", vec4.1)
        .bool("HAS_ADD", add.is_some())
        .alias("TADD", add.unwrap_or(ta).wgsl())
        .alias("TA", ta.wgsl())
        .alias("TB", tb.wgsl())
        .alias("TY", ty.wgsl())
}

/// Every variant [`matmul`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for v in Variant::all() {
        for t in [false, true] {
            // (a, b, output): f16 weights under f16 or f32 activations, and the f32
            // mask features of the decoder's einsum as b.
            for (ta, tb, ty) in [
                (DType::F16, DType::F16, DType::F16),
                (DType::F32, DType::F16, DType::F32),
                (DType::F16, DType::F16, DType::F32),
                (DType::F16, DType::F32, DType::F16),
                (DType::F16, DType::F32, DType::F32),
                (DType::F32, DType::F32, DType::F32),
            ] {
                if matches!(v, Variant::Coop(_)) && (ta, tb) != (DType::F16, DType::F16) {
                    continue; // f32 operands take the tiled core
                }
                // An added A (either dtype) only in Linear layout, where the model uses it.
                let adds = [None, Some(DType::F16), Some(DType::F32)];
                for add in adds.into_iter().filter(|a| t || a.is_none()) {
                    for &va in gemm::vec4_choices(v) {
                        for &vb in gemm::vec4_choices(v) {
                            let src = source(v, t, add, (ta, tb, ty), (va, vb), false);
                            out.extend(gemm::with_every_epilogue(src));
                        }
                    }
                }
                // RoPE in EVA02's q, k, v: Linear layout, no embedding, tiled or coop.
                if t && v != Variant::Plain {
                    let src = source(v, t, None, (ta, tb, ty), (true, true), true);
                    out.extend(gemm::with_every_epilogue(src));
                }
            }
        }
    }
    out
}

/// Whether [`matmul`]'s core reads `a` and `b` four at a time: A is contiguous along K,
/// B along K with `trans_b`, else along N.
fn reads_vec4(
    pb: &PlanBuilder,
    v: Variant,
    (a, b): (TensorId, TensorId),
    (n, k): (usize, usize),
    trans_b: bool,
) -> (bool, bool) {
    let b_len = if trans_b { k } else { n };
    (
        gemm::reads_vec4(pb, v, a, k),
        gemm::reads_vec4(pb, v, b, b_len),
    )
}

/// Dimensions of a matmul: (batch, M, N, K, whether `b` is batched).
fn dims(
    sa: &[usize],
    sb: &[usize],
    trans_b: bool,
) -> std::result::Result<(usize, usize, usize, usize, bool), String> {
    if sa.len() < 2 || !(2..=3).contains(&sb.len()) {
        return Err(format!("a {sa:?} needs rank >= 2 and b {sb:?} rank 2 or 3"));
    }
    let (m, k) = (sa[sa.len() - 2], sa[sa.len() - 1]);
    let batch = numel(&sa[..sa.len() - 2]);
    let (kb, n) = match trans_b {
        false => (sb[sb.len() - 2], sb[sb.len() - 1]),
        true => (sb[sb.len() - 1], sb[sb.len() - 2]),
    };
    if kb != k {
        let layout = if trans_b { "[N, K]" } else { "[K, N]" };
        return Err(format!(
            "a {sa:?} has K = {k}, but b {sb:?} (as {layout}) has K = {kb}"
        ));
    }
    let batched = sb.len() == 3;
    if batched && sb[0] != batch {
        return Err(format!(
            "a {sa:?} has batch {batch}, but b {sb:?} has batch {}",
            sb[0]
        ));
    }
    Ok((batch, m, n, k, batched))
}

/// Records `act(a @ b + bias) + residual`. See the module doc for shapes.
pub fn matmul(pb: &mut PlanBuilder, a: TensorId, b: TensorId, opt: &Matmul) -> Result<TensorId> {
    let (sa, sb) = (pb.shape(a).to_vec(), pb.shape(b).to_vec());
    let (batch, m, n, k, batched) =
        dims(&sa, &sb, opt.trans_b).map_err(|e| shape_err("matmul", e))?;
    let mut out_shape = sa.clone();
    *out_shape.last_mut().unwrap() = n; // rank >= 2 was checked above
    let ep = &opt.epilogue;
    let ty = opt.out.unwrap_or(pb.dtype(a));
    ep.check(pb, "matmul", n, pb.dtype(b), &out_shape, ty)?;
    check_add(pb, "matmul", a, opt.a_add)?;
    let label = format!("matmul({}, {})", pb.short(a), pb.short(b));
    let c = pb.temp(&label, &out_shape, ty);
    let vec4 = reads_vec4(pb, opt.variant, (a, b), (n, k), opt.trans_b);
    let src = ep.define(source(
        opt.variant,
        opt.trans_b,
        opt.a_add.map(|t| pb.dtype(t)),
        (pb.dtype(a), pb.dtype(b), ty),
        vec4,
        false,
    ));
    let params = [
        m,
        n,
        k,
        m * k,
        if batched { k * n } else { 0 },
        m * n,
        0,
        batch,
        0,
        0,
        0,
        0,
    ];
    let mut binds = ep.binds(&params, a, b, c);
    binds.push(opt.a_add.map_or(Bind::Unused, Bind::Read));
    binds.push(gemm::vec4_bind(a, vec4.0));
    binds.push(gemm::vec4_bind(b, vec4.1));
    pb.dispatch(&label, src, binds, opt.variant.groups(m, n, batch))?;
    pb.count_flops(2 * batch * m * n * k);
    Ok(c)
}

/// `a' @ w[p]^T + bias[p]` for every plane p of `w` [P, N, K] (Linear layout, as one
/// weight file's P layers of one input stacked), in one dispatch: P outputs [M, N] of
/// dtype `out`. They are views of one [P * Mp, N] tensor, Mp >= M the least row count
/// at which every plane starts at an offset the adapter binds; `bias` is [P, N].
/// `a_add`: `(t, n)`, a tensor of `a`'s shape that planes `p < n` read added
/// (`a' = a + t`; the others `a' = a`), or none. `rope`: rotated as [`PlaneRope`] says,
/// where [`rope_fits`] (an error elsewhere), and only without `a_add`.
#[allow(clippy::too_many_arguments)]
pub fn linear_planes(
    pb: &mut PlanBuilder,
    a: TensorId,
    a_add: Option<(TensorId, usize)>,
    w: TensorId,
    bias: Option<TensorId>,
    out: DType,
    variant: Variant,
    rope: Option<PlaneRope>,
) -> Result<Vec<TensorId>> {
    let (sa, sw) = (pb.shape(a).to_vec(), pb.shape(w).to_vec());
    let bad = |d: &str| shape_err("linear_planes", format!("a {sa:?}, w {sw:?}: {d}"));
    if sa.len() != 2 || sw.len() != 3 || sw[2] != sa[1] || sw[0] == 0 {
        return Err(bad("need a [M, K] and w [P, N, K]"));
    }
    let (m, k, planes, n) = (sa[0], sa[1], sw[0], sw[1]);
    if let Some(b) = bias {
        if pb.shape(b) != [planes, n] || pb.dtype(b) != pb.dtype(w) {
            return Err(bad(&format!(
                "bias {:?} {:?} must be [{planes}, {n}] {:?}",
                pb.shape(b),
                pb.dtype(b),
                pb.dtype(w)
            )));
        }
    }
    let (add, added) = match a_add {
        Some((t, n)) => (Some(t), n),
        None => (None, 0),
    };
    check_add(pb, "linear_planes", a, add)?;
    let rope_params = match rope {
        Some(r) => {
            check_rope(pb, r, (m, n, planes), variant, add.is_some()).map_err(|e| bad(&e))?
        }
        None => [0; 4],
    };
    let mp = pb.bindable_rows(m, n * out.size());
    let label = format!("matmul({}, {})", pb.short(a), pb.short(w));
    let c = pb.temp(&label, &[planes * mp, n], out);
    let ep = Epilogue {
        bias,
        ..Default::default()
    };
    let add_dtype = add.map(|t| pb.dtype(t));
    let vec4 = reads_vec4(pb, variant, (a, w), (n, k), true);
    let types = (pb.dtype(a), pb.dtype(w), out);
    let src = ep.define(source(
        variant,
        true,
        add_dtype,
        types,
        vec4,
        rope.is_some(),
    ));
    // A shared by every plane (batch stride 0); w, bias and C one plane per batch.
    let mut params = vec![m, n, k, 0, n * k, mp * n, n, added];
    params.extend(rope_params);
    let mut binds = ep.binds(&params, a, w, c);
    binds.push(add.map_or(Bind::Unused, Bind::Read));
    binds.push(gemm::vec4_bind(a, vec4.0));
    binds.push(gemm::vec4_bind(w, vec4.1));
    if let Some(r) = rope {
        binds.extend([Bind::Read(r.cos), Bind::Read(r.sin)]);
    }
    pb.dispatch(&label, src, binds, variant.groups(m, n, planes))?;
    pb.count_flops(2 * planes * m * n * k);
    (0..planes)
        .map(|p| super::layout::slice_rows(pb, c, p * mp, m))
        .collect()
}

/// The params `rope` gives a [`linear_planes`] of (M, N, planes) on `v` (rope_below,
/// rope_start, rope_count, head_dim), or why it cannot run there.
fn check_rope(
    pb: &PlanBuilder,
    r: PlaneRope,
    (m, n, planes): (usize, usize, usize),
    v: Variant,
    added: bool,
) -> std::result::Result<[usize; 4], String> {
    if !rope_fits(pb.ctx(), v) || added {
        return Err(format!("RoPE in the epilogue needs a tiled or coop core with 10 storage buffers and no added input (got {v:?})"));
    }
    let ts = pb.shape(r.cos).to_vec();
    let head_dim = n / r.heads.max(1);
    let ok = r.heads > 0
        && n.is_multiple_of(r.heads)
        && head_dim.is_multiple_of(2)
        && ts.len() == 2
        && ts[1] == head_dim
        && pb.shape(r.sin) == ts
        && pb.dtype(r.cos) == DType::F32
        && pb.dtype(r.sin) == DType::F32
        && r.start + ts[0] <= m
        && r.planes <= planes;
    if !ok {
        return Err(format!(
            "RoPE tables {ts:?} ({} heads, rows {}.., {} planes) do not fit [{m}, {n}] x {planes}",
            r.heads, r.start, r.planes
        ));
    }
    Ok([r.planes, r.start, ts[0], head_dim])
}

/// Checks that `add`, if any, has `a`'s shape.
fn check_add(pb: &PlanBuilder, op: &'static str, a: TensorId, add: Option<TensorId>) -> Result<()> {
    match add {
        Some(t) if pb.shape(t) != pb.shape(a) => Err(shape_err(
            op,
            format!("added {:?} must be a's {:?}", pb.shape(t), pb.shape(a)),
        )),
        _ => Ok(()),
    }
}

/// CPU reference of [`matmul`], plain loops in f32 (rows shared out over the cores).
pub fn matmul_ref(
    a: &HostTensor,
    b: &HostTensor,
    trans_b: bool,
    bias: Option<&HostTensor>,
    act: Activation,
    residual: Option<&HostTensor>,
) -> HostTensor {
    let (batch, m, n, k, batched) =
        dims(&a.shape, &b.shape, trans_b).expect("matmul_ref: bad shapes");
    let mut out_shape = a.shape.clone();
    *out_shape.last_mut().unwrap() = n;
    let mut c = vec![0f32; batch * m * n];
    for_each_row(&mut c, n, |r, row| {
        let (bt, i) = (r / m, r % m);
        let ar = &a.data[(bt * m + i) * k..][..k];
        let bb = &b.data[if batched { bt * k * n } else { 0 }..][..k * n];
        if trans_b {
            // b is [N, K]: each output is the dot product of two rows.
            for (j, out) in row.iter_mut().enumerate() {
                *out = dot(ar, &bb[j * k..][..k]);
            }
        } else {
            for (kk, &av) in ar.iter().enumerate() {
                for (out, &bv) in row.iter_mut().zip(&bb[kk * n..][..n]) {
                    *out += av * bv;
                }
            }
        }
        for (j, out) in row.iter_mut().enumerate() {
            let res = residual.map(|t| t.data[r * n + j]);
            *out = Epilogue::apply(act, *out, bias.map(|b| b.data[j]), res);
        }
    });
    HostTensor::new(&out_shape, c)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::rope::{eva02_tables, rope_ref};
    use crate::testing::{assert_close, fast_gemm_variants, gpu, run_plan, seed, Rng};

    /// Records, runs and compares one matmul; returns (rel_l2, max_abs).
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
                a_add: None,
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
    const REL: f64 = 2e-3;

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
                for v in [Variant::Plain, Variant::Tiled] {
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
        let pi = pi.map(|t| (t, added));
        let outs = linear_planes(&mut pb, ai, pi, wi, Some(bi), DType::F16, v, None).unwrap();
        assert_eq!(
            pb.len(),
            1,
            "one dispatch for every plane (outputs are views)"
        );
        outs.iter().for_each(|&o| pb.keep(o));
        let plan = pb.finish().unwrap();
        plan.write(gpu(), ai, &a.data).unwrap();
        if let (Some((pi, _)), Some(pos)) = (pi, &pos) {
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
        let outs =
            linear_planes(&mut pb, ai, None, wi, Some(bi), DType::F16, v, Some(rope)).unwrap();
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
            None,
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
}
