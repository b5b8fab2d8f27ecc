//! Transposed convolution whose kernel equals its stride (OT-Drive's 2x2 stride 2
//! patch_expand), batch 1, as a GEMM scattered into the upsampled output.
//!
//! - `x`: [Cin, H, W]. `w`: [Cin, Cout, s, s] (PyTorch's ConvTranspose2d layout).
//! - `bias`: \[Cout]. Output: [Cout, H*s, W*s].

use super::activation::Activation;
use super::gemm::{self, Epilogue, Variant};
use super::rows::for_each_row;
use crate::error::{shape_err, Result};
use crate::gpu::{PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/conv_transpose.wgsl");

/// `vec_b`: x is read four at a time ([`gemm::reads_vec4`]).
fn source(v: Variant, t: DType, vec_b: bool) -> ShaderSource {
    // The weights and the input are read as stored.
    v.source("conv_transpose", SHADER, (t, t))
        .alias("T", t.wgsl())
        .bool("VEC_B", vec_b)
}

/// Every variant [`conv_transpose`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for v in Variant::all() {
        for t in [DType::F16, DType::F32] {
            if matches!(v, Variant::Coop(_)) && t != DType::F16 {
                continue; // f32 operands take the tiled core
            }
            for &vec_b in gemm::vec4_choices(v) {
                out.extend(gemm::with_every_epilogue(source(v, t, vec_b)));
            }
        }
    }
    out
}

fn check_shapes(sx: &[usize], sw: &[usize]) -> std::result::Result<usize, String> {
    if sx.len() != 3 || sw.len() != 4 || sw[0] != sx[0] || sw[2] != sw[3] || sw[2] == 0 {
        return Err(format!(
            "x {sx:?} must be [Cin, H, W] and w {sw:?} [Cin, Cout, s, s] with the same Cin and a square kernel"
        ));
    }
    Ok(sw[2])
}

/// Records the transposed convolution (stride = kernel size). See the module doc.
pub fn conv_transpose(
    pb: &mut PlanBuilder,
    x: TensorId,
    w: TensorId,
    epilogue: &Epilogue,
    variant: Variant,
) -> Result<TensorId> {
    let (sx, sw) = (pb.shape(x).to_vec(), pb.shape(w).to_vec());
    let s = check_shapes(&sx, &sw).map_err(|e| shape_err("conv_transpose", e))?;
    let (cin, h, wd, cout, t) = (sx[0], sx[1], sx[2], sw[1], pb.dtype(x));
    let out_shape = vec![cout, h * s, wd * s];
    if pb.dtype(w) != t {
        return Err(shape_err(
            "conv_transpose",
            format!("w is {:?}, x {t:?}", pb.dtype(w)),
        ));
    }
    epilogue.check(pb, "conv_transpose", cout, t, &out_shape, t)?;
    let label = format!("conv_transpose({}, {})", pb.short(x), pb.short(w));
    let y = pb.temp(&label, &out_shape, t);
    // x [Cin, H W] is B, contiguous along N = H W.
    let vec_b = gemm::reads_vec4(pb, variant, x, h * wd);
    let mut binds = epilogue.binds(&[cin, h, wd, cout, s], x, w, y);
    binds.push(gemm::vec4_bind(x, vec_b));
    let src = epilogue.define(source(variant, t, vec_b));
    pb.dispatch(&label, src, binds, variant.groups(cout * s * s, h * wd, 1))?;
    pb.count_flops(2 * cin * cout * s * s * h * wd);
    Ok(y)
}

/// CPU reference of [`conv_transpose`]: every input pixel paints an s x s block.
pub fn conv_transpose_ref(
    x: &HostTensor,
    w: &HostTensor,
    bias: Option<&HostTensor>,
    act: Activation,
) -> HostTensor {
    let s = check_shapes(&x.shape, &w.shape).expect("conv_transpose_ref: bad shapes");
    let (cin, h, wd, cout) = (x.shape[0], x.shape[1], x.shape[2], w.shape[1]);
    let (ho, wo) = (h * s, wd * s);
    let mut y = vec![0f32; cout * ho * wo];
    for_each_row(&mut y, ho * wo, |co, plane| {
        // Each output sums over ci in order; ci is the outer loop so that the inner one
        // runs along contiguous rows of x and of the output.
        for ci in 0..cin {
            let xc = &x.data[ci * h * wd..][..h * wd];
            let wc = &w.data[(ci * cout + co) * s * s..][..s * s];
            for oy in 0..ho {
                let (xr, wr) = (&xc[(oy / s) * wd..][..wd], &wc[(oy % s) * s..][..s]);
                for (ox, out) in plane[oy * wo..][..wo].iter_mut().enumerate() {
                    *out += xr[ox / s] * wr[ox % s];
                }
            }
        }
        for v in plane.iter_mut() {
            *v = Epilogue::apply(act, *v, bias.map(|b| b.data[co]), None);
        }
    });
    HostTensor::new(&[cout, ho, wo], y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{
        assert_close, fast_gemm_variants, gemm_variants, gpu, run_plan, seed, Rng,
    };

    fn check(v: Variant, sx: [usize; 3], sw: [usize; 4], act: Activation, rng: &mut Rng) {
        let x = rng.tensor(&sx, 1.0, DType::F16);
        let w = rng.tensor(&sw, 1.0 / (sw[0] as f32).sqrt(), DType::F16);
        let b = rng.tensor(&[sw[1]], 0.5, DType::F16);
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &sx, DType::F16);
        let wi = pb.constant("w", &w, DType::F16);
        let bi = pb.constant("b", &b, DType::F16);
        let ep = Epilogue {
            bias: Some(bi),
            act,
            residual: None,
        };
        let y = conv_transpose(&mut pb, xi, wi, &ep, v).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let got = run_plan(&plan, &[(xi, &x)], y);
        let want = conv_transpose_ref(&x, &w, Some(&b), act);
        // f16 output rounding (2^-11 relative) dominates.
        assert_close(
            &format!("{v:?} convT {sx:?} * {sw:?} {act:?}"),
            &got,
            &want,
            2e-3,
            2e-2,
        );
    }

    #[test]
    fn every_core_matches_reference_on_odd_shapes() {
        let mut rng = Rng::new(seed());
        for v in gemm_variants() {
            check(v, [7, 9, 13], [7, 11, 2, 2], Activation::Gelu, &mut rng);
            // H W = 12: x is read four at a time.
            check(v, [5, 3, 4], [5, 3, 3, 3], Activation::None, &mut rng);
        }
    }

    #[test]
    fn patch_expand_2x2_stride_2_at_32x32x768() {
        // patch_expand1: 768 x 32x32 -> 768 x 64x64, BN folded, GELU.
        let mut rng = Rng::new(seed());
        for v in fast_gemm_variants() {
            check(
                v,
                [768, 32, 32],
                [768, 768, 2, 2],
                Activation::Gelu,
                &mut rng,
            );
        }
    }

    #[test]
    fn mismatched_channels_are_an_error() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[3, 8, 8], DType::F16);
        let w = pb.input("w", &[4, 5, 2, 2], DType::F16);
        let e = conv_transpose(&mut pb, x, w, &Epilogue::default(), Variant::Tiled)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("conv_transpose:") && e.contains("[3, 8, 8]"),
            "{e}"
        );
    }
}
