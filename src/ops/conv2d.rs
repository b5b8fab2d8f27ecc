//! 2-D convolution as an implicit GEMM (no im2col buffer), batch 1.
//!
//! - `x`: [Cin, H, W]. `w`: [Cout, Cin, kh, kw] (PyTorch's layout). `bias`: \[Cout].
//! - Output: [Cout, Ho, Wo], or token-major [Ho*Wo, Cout] with `out_tokens` (the patch
//!   embedding feeds a transformer). `Ho = (H + 2 pad - kh) / stride + 1`.
//! - Dtypes: `x`, `w` and `bias` share one; the output (and residual) is `x`'s or f32.
//! - Covers the 16x16 stride-16 patch embedding, 3x3 stride 1 and 2, and 1x1.

use super::activation::Activation;
use super::gemm::{self, Epilogue, Variant};
use super::layout::transpose_ref;
use super::rows::for_each_row;
use crate::error::{shape_err, Result};
use crate::gpu::{PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/conv2d.wgsl");

/// Options of [`conv2d`].
#[derive(Clone, Copy, Debug)]
pub struct Conv2d {
    pub stride: usize,
    pub pad: usize,
    pub epilogue: Epilogue,
    /// Write [Ho*Wo, Cout] instead of [Cout, Ho, Wo].
    pub out_tokens: bool,
    /// Output dtype; `None` keeps `x`'s.
    pub out: Option<DType>,
    pub variant: Variant,
}

impl Default for Conv2d {
    fn default() -> Self {
        Conv2d {
            stride: 1,
            pad: 0,
            epilogue: Epilogue::default(),
            out_tokens: false,
            out: None,
            variant: Variant::Tiled,
        }
    }
}

/// `vec_a`: the weights are read four at a time ([`gemm::reads_vec4`]).
fn source(v: Variant, out_tokens: bool, t: DType, ty: DType, vec_a: bool) -> ShaderSource {
    // The weights (A) and the image's patches (B, zero outside it) are read as stored.
    v.source("conv2d", SHADER, (t, t))
        .bool("OUT_TOKENS", out_tokens)
        .bool("VEC_A", vec_a)
        .alias("T", t.wgsl())
        .alias("TY", ty.wgsl())
}

/// Every variant [`conv2d`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for v in Variant::all() {
        for tokens in [false, true] {
            for (t, ty) in [
                (DType::F16, DType::F16),
                (DType::F32, DType::F32),
                (DType::F16, DType::F32),
            ] {
                if matches!(v, Variant::Coop(_)) && t != DType::F16 {
                    continue; // f32 operands take the tiled core
                }
                for &vec_a in gemm::vec4_choices(v) {
                    out.extend(gemm::with_every_epilogue(source(v, tokens, t, ty, vec_a)));
                }
            }
        }
    }
    out
}

/// Output spatial size, or why there is none.
fn out_size(
    sx: &[usize],
    sw: &[usize],
    stride: usize,
    pad: usize,
) -> std::result::Result<(usize, usize), String> {
    if sx.len() != 3 || sw.len() != 4 || sw[1] != sx[0] {
        return Err(format!(
            "x {sx:?} must be [Cin, H, W] and w {sw:?} [Cout, Cin, kh, kw] with the same Cin"
        ));
    }
    if stride == 0 || sx[1] + 2 * pad < sw[2] || sx[2] + 2 * pad < sw[3] {
        return Err(format!(
            "kernel {:?} with stride {stride}, pad {pad} does not fit x {sx:?}",
            &sw[2..]
        ));
    }
    Ok((
        (sx[1] + 2 * pad - sw[2]) / stride + 1,
        (sx[2] + 2 * pad - sw[3]) / stride + 1,
    ))
}

/// Records the convolution. See the module doc for shapes.
pub fn conv2d(pb: &mut PlanBuilder, x: TensorId, w: TensorId, opt: &Conv2d) -> Result<TensorId> {
    let (sx, sw) = (pb.shape(x).to_vec(), pb.shape(w).to_vec());
    let (ho, wo) = out_size(&sx, &sw, opt.stride, opt.pad).map_err(|e| shape_err("conv2d", e))?;
    let (cin, cout, t) = (sx[0], sw[0], pb.dtype(x));
    let out_shape = if opt.out_tokens {
        vec![ho * wo, cout]
    } else {
        vec![cout, ho, wo]
    };
    if pb.dtype(w) != t {
        return Err(shape_err(
            "conv2d",
            format!("w is {:?}, x {t:?}", pb.dtype(w)),
        ));
    }
    let ep = &opt.epilogue;
    let ty = opt.out.unwrap_or(t);
    ep.check(pb, "conv2d", cout, t, &out_shape, ty)?;
    let label = format!("conv2d({}, {})", pb.short(x), pb.short(w));
    let y = pb.temp(&label, &out_shape, ty);
    let params = [
        cin, sx[1], sx[2], cout, ho, wo, sw[2], sw[3], opt.stride, opt.pad,
    ];
    // The weights [Cout, Cin, kh, kw] are A, contiguous along K = Cin kh kw.
    let vec_a = gemm::reads_vec4(pb, opt.variant, w, cin * sw[2] * sw[3]);
    let mut binds = ep.binds(&params, x, w, y);
    binds.push(gemm::vec4_bind(w, vec_a));
    let src = ep.define(source(opt.variant, opt.out_tokens, t, ty, vec_a));
    pb.dispatch(&label, src, binds, opt.variant.groups(cout, ho * wo, 1))?;
    pb.count_flops(2 * cout * ho * wo * cin * sw[2] * sw[3]);
    Ok(y)
}

/// CPU reference of [`conv2d`]: the direct seven-loop convolution in f32.
pub fn conv2d_ref(
    x: &HostTensor,
    w: &HostTensor,
    bias: Option<&HostTensor>,
    stride: usize,
    pad: usize,
    act: Activation,
    out_tokens: bool,
) -> HostTensor {
    let (ho, wo) = out_size(&x.shape, &w.shape, stride, pad).expect("conv2d_ref: bad shapes");
    let (cin, h, wd) = (x.shape[0], x.shape[1], x.shape[2]);
    let (cout, kh, kw) = (w.shape[0], w.shape[2], w.shape[3]);
    // Channel-major first, one output channel per row; token-major is a transpose after.
    let mut y = vec![0f32; cout * ho * wo];
    for_each_row(&mut y, ho * wo, |co, plane| {
        // Each output sums over (ci, ky, kx) in order, skipping taps in the padding; the
        // taps are the outer loops so that the inner one runs along an output row.
        for ci in 0..cin {
            for ky in 0..kh {
                for kx in 0..kw {
                    let wv = w.data[((co * cin + ci) * kh + ky) * kw + kx];
                    for oy in 0..ho {
                        let iy = (oy * stride + ky) as isize - pad as isize;
                        if iy < 0 || iy >= h as isize {
                            continue;
                        }
                        let xr = &x.data[(ci * h + iy as usize) * wd..][..wd];
                        for (ox, out) in plane[oy * wo..][..wo].iter_mut().enumerate() {
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if ix >= 0 && ix < wd as isize {
                                *out += xr[ix as usize] * wv;
                            }
                        }
                    }
                }
            }
        }
        for v in plane.iter_mut() {
            *v = Epilogue::apply(act, *v, bias.map(|b| b.data[co]), None);
        }
    });
    let chw = HostTensor::new(&[cout, ho, wo], y);
    if out_tokens {
        transpose_ref(&chw, &[ho * wo, cout])
    } else {
        chw
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{
        assert_close, fast_gemm_variants, gemm_variants, gpu, run_plan, seed, Rng,
    };

    // f16 output rounding dominates (2^-11 relative); f32 accumulation.
    const REL: f64 = 2e-3;

    #[allow(clippy::too_many_arguments)] // one case's every parameter, named at the call
    fn check(
        v: Variant,
        sx: [usize; 3],
        sw: [usize; 4],
        stride: usize,
        pad: usize,
        act: Activation,
        out_tokens: bool,
        out: DType,
        rng: &mut Rng,
    ) {
        let x = rng.tensor(&sx, 1.0, DType::F16);
        let fan_in = (sw[1] * sw[2] * sw[3]) as f32;
        let w = rng.tensor(&sw, 1.0 / fan_in.sqrt(), DType::F16);
        let b = rng.tensor(&[sw[0]], 0.5, DType::F16);
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &sx, DType::F16);
        let wi = pb.constant("w", &w, DType::F16);
        let bi = pb.constant("b", &b, DType::F16);
        let opt = Conv2d {
            stride,
            pad,
            epilogue: Epilogue {
                bias: Some(bi),
                act,
                residual: None,
            },
            out_tokens,
            out: Some(out),
            variant: v,
        };
        let y = conv2d(&mut pb, xi, wi, &opt).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        let want = conv2d_ref(&x, &w, Some(&b), stride, pad, act, out_tokens);
        let what = format!(
            "{v:?} conv {sx:?} * {sw:?} s{stride} p{pad} {act:?} tokens={out_tokens} -> {out:?}"
        );
        if out == DType::F16 {
            assert_close(&what, &got, &want, REL, 2e-2);
        } else {
            // f32 output: only the summation order differs (K = Cin kh kw <= 2304 terms,
            // about sqrt(K) 2^-24 = 3e-6 relative).
            assert_close(&what, &got, &want, 1e-5, 1e-4);
        }
    }

    #[test]
    fn every_core_matches_reference_on_odd_shapes() {
        let mut rng = Rng::new(seed());
        for v in gemm_variants() {
            check(
                v,
                [5, 19, 23],
                [7, 5, 3, 3],
                1,
                1,
                Activation::Relu,
                false,
                DType::F16,
                &mut rng,
            );
            check(
                v,
                [6, 21, 18],
                [9, 6, 3, 3],
                2,
                1,
                Activation::Gelu,
                false,
                DType::F16,
                &mut rng,
            );
            // K = 4 x 3 x 3 = 36: the weights are read four at a time.
            check(
                v,
                [4, 13, 11],
                [7, 4, 3, 3],
                1,
                1,
                Activation::None,
                false,
                DType::F16,
                &mut rng,
            );
            check(
                v,
                [13, 11, 7],
                [67, 13, 1, 1],
                1,
                0,
                Activation::None,
                true,
                DType::F16,
                &mut rng,
            );
            check(
                v,
                [3, 48, 40],
                [70, 3, 16, 16],
                16,
                0,
                Activation::None,
                true,
                DType::F16,
                &mut rng,
            );
        }
    }

    #[test]
    fn f32_output_matches_reference_at_odd_shapes_and_the_mask_feature_conv() {
        // The decoder's f32 mask features: 1x1 256 -> 256 at 128x128, and an odd 3x3.
        let mut rng = Rng::new(seed());
        for v in crate::testing::f32_gemm_variants() {
            check(
                v,
                [5, 19, 23],
                [7, 5, 3, 3],
                1,
                1,
                Activation::Relu,
                false,
                DType::F32,
                &mut rng,
            );
        }
        for v in crate::testing::tiled_gemm_variants() {
            check(
                v,
                [256, 128, 128],
                [256, 256, 1, 1],
                1,
                0,
                Activation::None,
                false,
                DType::F32,
                &mut rng,
            );
        }
    }

    #[test]
    fn patch_embedding_16x16_stride_16_at_512x512() {
        // EVA02-B/16: 3 -> 768 channels, 512x512 -> 32x32 tokens, written token-major.
        let mut rng = Rng::new(seed());
        for v in fast_gemm_variants() {
            check(
                v,
                [3, 512, 512],
                [768, 3, 16, 16],
                16,
                0,
                Activation::None,
                true,
                DType::F16,
                &mut rng,
            );
        }
    }

    #[test]
    fn patch_merge_3x3_stride_2_at_32x32x768() {
        // patch_merge1: 768 x 32x32 -> 768 x 16x16, BN folded, GELU.
        let mut rng = Rng::new(seed());
        for v in fast_gemm_variants() {
            check(
                v,
                [768, 32, 32],
                [768, 768, 3, 3],
                2,
                1,
                Activation::Gelu,
                false,
                DType::F16,
                &mut rng,
            );
        }
    }

    #[test]
    fn input_proj_1x1_at_64x64x768() {
        // Pixel decoder input_convs: 768 -> 256 at 64x64.
        let mut rng = Rng::new(seed());
        for v in fast_gemm_variants() {
            check(
                v,
                [768, 64, 64],
                [256, 768, 1, 1],
                1,
                0,
                Activation::None,
                false,
                DType::F16,
                &mut rng,
            );
        }
    }

    #[test]
    fn bad_shapes_are_errors_naming_the_op() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[3, 8, 8], DType::F16);
        let w = pb.input("w", &[4, 5, 3, 3], DType::F16);
        let e = conv2d(&mut pb, x, w, &Conv2d::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("conv2d:") && e.contains("[3, 8, 8]") && e.contains("[4, 5, 3, 3]"),
            "{e}"
        );
        let w = pb.input("w2", &[4, 3, 9, 9], DType::F16);
        let e = conv2d(&mut pb, x, w, &Conv2d::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not fit"), "{e}");
    }
}
