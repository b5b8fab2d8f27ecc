//! Resize of a [C, H, W] map to [C, Ho, Wo], as PyTorch's `F.interpolate` with a target
//! size: bilinear with `align_corners=False`, or nearest. Math in f32.

use super::elementwise::{define_then, then_ref, then_scale, then_variants, Unary};
use super::layout::transpose_ref;
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/resize.wgsl");
const QUAD: &str = include_str!("../../shaders/resize_quad.wgsl");
/// The bilinear taps, shared with [`super::mask_hide`].
pub(crate) const TAPS: &str = include_str!("../../shaders/resize_taps.wgsl");

/// Interpolation mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Half-pixel centres, no antialiasing (`align_corners=False`).
    Bilinear,
    /// `floor(dst * in / out)`, PyTorch's legacy `nearest`.
    Nearest,
}

/// What [`resize_to`] does to its output beyond [`resize`].
#[derive(Clone, Copy, Debug, Default)]
pub struct ResizeOpt {
    /// Applied to each output in the same dispatch (the decoder's `SigmoidBelowHalf`).
    pub then: Option<Unary>,
    /// The output is [Ho Wo, C], a token per pixel, instead of [C, Ho, Wo].
    pub tokens: bool,
}

/// The kernel: `quad`, four outputs per invocation (`resize_quad.wgsl`), else one.
fn source(mode: Mode, t: DType, ty: DType, opt: ResizeOpt, quad: bool) -> ShaderSource {
    let src = match quad {
        true => ShaderSource::new("resize", "main4", &[SHADER, TAPS, QUAD]),
        false => ShaderSource::new("resize", "main", &[SHADER, TAPS]),
    };
    let src = src
        .bool("BILINEAR", mode == Mode::Bilinear)
        .bool("TOKENS", opt.tokens)
        .alias("T", t.wgsl())
        .alias("TY", ty.wgsl());
    define_then(src, opt.then)
}

/// Every variant [`resize_to`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let ts = [DType::F16, DType::F32];
    let mut v = Vec::new();
    for mode in [Mode::Bilinear, Mode::Nearest] {
        for t in ts {
            for ty in ts {
                for tokens in [false, true] {
                    for then in then_variants() {
                        for quad in [false, true] {
                            v.push(source(mode, t, ty, ResizeOpt { then, tokens }, quad));
                        }
                    }
                }
            }
        }
    }
    v
}

/// Records the resize of `x` [C, H, W] to [C, size.0, size.1], output dtype `out`.
pub fn resize(
    pb: &mut PlanBuilder,
    x: TensorId,
    size: (usize, usize),
    mode: Mode,
    out: DType,
) -> Result<TensorId> {
    resize_to(pb, x, size, mode, out, ResizeOpt::default())
}

/// [`resize`], then what `opt` asks, in the same dispatch.
pub fn resize_to(
    pb: &mut PlanBuilder,
    x: TensorId,
    size: (usize, usize),
    mode: Mode,
    out: DType,
    opt: ResizeOpt,
) -> Result<TensorId> {
    record(pb, x, size, (mode, out, opt), None)
}

/// [`resize_to`] with four outputs per invocation where y's contiguous axis (Wo, or C as
/// tokens) is a multiple of 4 and y starts 16-byte aligned, unless `quad` (tests) says.
fn record(
    pb: &mut PlanBuilder,
    x: TensorId,
    size: (usize, usize),
    (mode, out, opt): (Mode, DType, ResizeOpt),
    quad: Option<bool>,
) -> Result<TensorId> {
    let sx = pb.shape(x).to_vec();
    if sx.len() != 3 || sx.contains(&0) || size.0 == 0 || size.1 == 0 {
        return Err(shape_err(
            "resize",
            format!("x {sx:?} must be a non-empty [C, H, W] and the size {size:?} non-zero"),
        ));
    }
    let (c, ho, wo) = (sx[0], size.0, size.1);
    let label = format!("resize({})", pb.short(x));
    let shape = match opt.tokens {
        true => vec![ho * wo, c],
        false => vec![c, ho, wo],
    };
    let y = pb.temp(&label, &shape, out);
    let mut params: Vec<u32> = [c, sx[1], sx[2], ho, wo]
        .iter()
        .map(|&v| v as u32)
        .collect();
    params.push(then_scale(opt.then));
    let run = y_run(c, wo, opt.tokens);
    let quad = quad.unwrap_or_else(|| run.is_multiple_of(4) && pb.vec4_aligned(y));
    let mut binds = vec![Bind::Params(params), Bind::Read(x), Bind::Write(y)];
    let mut outputs = c * ho * wo;
    if quad {
        binds.push(Bind::Write(y)); // again, as the vec4 y4
        outputs /= 4;
    }
    let groups = grid_1d(pb.ctx(), (outputs as u32).div_ceil(WG_1D));
    let src = source(mode, pb.dtype(x), out, opt, quad);
    pb.dispatch(&label, src, binds, groups)?;
    Ok(y)
}

/// The length of y's contiguous axis: Wo, or C where y is tokens.
fn y_run(c: usize, wo: usize, tokens: bool) -> usize {
    if tokens {
        c
    } else {
        wo
    }
}

/// CPU reference of [`resize_to`], from [`resize_ref`] and the elementwise and layout
/// references.
pub fn resize_to_ref(
    x: &HostTensor,
    size: (usize, usize),
    mode: Mode,
    opt: ResizeOpt,
) -> HostTensor {
    let y = then_ref(resize_ref(x, size, mode), opt.then);
    match opt.tokens {
        true => transpose_ref(&y, &[size.0 * size.1, x.shape[0]]),
        false => y,
    }
}

/// Source taps along one axis for bilinear: (i0, i1, weight of i1).
fn bilinear_taps(dst: usize, n_in: usize, n_out: usize) -> (usize, usize, f32) {
    let scale = n_in as f32 / n_out as f32;
    let src = ((dst as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(n_in - 1);
    (i0, (i0 + 1).min(n_in - 1), src - i0 as f32)
}

fn nearest_tap(dst: usize, n_in: usize, n_out: usize) -> usize {
    (((dst as f32) * (n_in as f32 / n_out as f32)).floor() as usize).min(n_in - 1)
}

/// CPU reference of [`resize`].
pub fn resize_ref(x: &HostTensor, size: (usize, usize), mode: Mode) -> HostTensor {
    let (c, h, w) = (x.shape[0], x.shape[1], x.shape[2]);
    let (ho, wo) = size;
    let at = |ch: usize, yy: usize, xx: usize| x.data[(ch * h + yy) * w + xx];
    let mut y = Vec::with_capacity(c * ho * wo);
    for ch in 0..c {
        for oy in 0..ho {
            for ox in 0..wo {
                y.push(match mode {
                    Mode::Nearest => at(ch, nearest_tap(oy, h, ho), nearest_tap(ox, w, wo)),
                    Mode::Bilinear => {
                        let (y0, y1, fy) = bilinear_taps(oy, h, ho);
                        let (x0, x1, fx) = bilinear_taps(ox, w, wo);
                        let top = at(ch, y0, x0) * (1.0 - fx) + at(ch, y0, x1) * fx;
                        let bottom = at(ch, y1, x0) * (1.0 - fx) + at(ch, y1, x1) * fx;
                        top * (1.0 - fy) + bottom * fy
                    }
                });
            }
        }
    }
    HostTensor::new(&[c, ho, wo], y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, assert_same_bits, gpu, run_plan, seed, Rng};

    /// Runs the resize of `x` (f16) as `how` says, one output per invocation or
    /// (`quad`) four, or as [`resize_to`] picks (`None`).
    fn resized(
        x: &HostTensor,
        size: (usize, usize),
        how: (Mode, DType, ResizeOpt),
        quad: Option<bool>,
    ) -> HostTensor {
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &x.shape, DType::F16);
        let y = record(&mut pb, xi, size, how, quad).unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        run_plan(&plan, &[(xi, x)], y)
    }

    /// The kernels for y's contiguous axis of length `run`: what resize_to picks, and
    /// each kernel forced where it applies (four at a time only where 4 divides `run`).
    fn kernels(run: usize) -> Vec<Option<bool>> {
        match run.is_multiple_of(4) {
            true => vec![None, Some(false), Some(true)],
            false => vec![None, Some(false)],
        }
    }

    fn check(
        shape: [usize; 3],
        size: (usize, usize),
        mode: Mode,
        out: DType,
        rng: &mut Rng,
    ) -> HostTensor {
        let x = rng.tensor(&shape, 1.0, DType::F16);
        let want = resize_ref(&x, size, mode);
        for quad in kernels(size.1) {
            let got = resized(&x, size, (mode, out, ResizeOpt::default()), quad);
            // f32 output: only the order of the lerps differs; f16: one rounding.
            let (rel, abs) = if out == DType::F32 {
                (1e-6, 1e-5)
            } else {
                (1e-3, 4e-3)
            };
            assert_close(
                &format!("{mode:?} {shape:?} -> {size:?} {out:?} quad {quad:?}"),
                &got,
                &want,
                rel,
                abs,
            );
        }
        x
    }

    #[test]
    fn bilinear_and_nearest_match_reference_up_and_down() {
        let mut rng = Rng::new(seed());
        for mode in [Mode::Bilinear, Mode::Nearest] {
            check([3, 7, 11], (19, 5), mode, DType::F32, &mut rng);
            check([2, 720, 1280], (512, 512), mode, DType::F16, &mut rng); // ORFD frame -> 512
        }
        check(
            [2, 32, 32],
            (128, 128),
            Mode::Bilinear,
            DType::F32,
            &mut rng,
        ); // score maps -> p1
        check(
            [2, 128, 128],
            (720, 1280),
            Mode::Bilinear,
            DType::F32,
            &mut rng,
        ); // logits -> frame
    }

    #[test]
    fn output_op_and_token_layout_match_the_composed_reference() {
        // The fused forms the model records: score maps resized to a level as tokens
        // (OT fusion), mask logits resized and thresholded (the decoder's hidden keys);
        // and a scaled, transposed one. Odd shapes, f32 output.
        let mut rng = Rng::new(seed());
        // Four channels as tokens and a width of 20 also run four outputs at a time.
        let cases = [
            ((2, 32, 32), (128, 128), None, true),
            ((3, 13, 9), (7, 17), Some(Unary::SigmoidBelowHalf), false),
            ((3, 13, 9), (7, 20), Some(Unary::SigmoidBelowHalf), false),
            ((3, 13, 9), (7, 17), Some(Unary::Scale(-2.5)), true),
            ((4, 13, 9), (7, 17), Some(Unary::Scale(-2.5)), true),
        ];
        for (((c, h, w), size, then, tokens), quad) in cases.into_iter().flat_map(|case| {
            let ((c, _, _), size, _, tokens) = case;
            kernels(y_run(c, size.1, tokens))
                .into_iter()
                .map(move |q| (case, q))
        }) {
            let x = rng.tensor(&[c, h, w], 1.0, DType::F16);
            let opt = ResizeOpt { then, tokens };
            let got = resized(&x, size, (Mode::Bilinear, DType::F32, opt), quad);
            let want = resize_to_ref(&x, size, Mode::Bilinear, opt);
            let what = format!("{opt:?} [{c}, {h}, {w}] -> {size:?} quad {quad:?}");
            assert_eq!(got.shape, want.shape, "{what}");
            if then == Some(Unary::SigmoidBelowHalf) {
                // A 0/1 decision on the interpolated value: equal wherever that value is
                // further from the threshold (0) than the lerps' order can move it.
                let plain = resize_ref(&x, size, Mode::Bilinear);
                let differ = (0..got.numel())
                    .filter(|&i| got.data[i] != want.data[i] && plain.data[i].abs() > 1e-5)
                    .count();
                assert_eq!(differ, 0, "{what}");
            } else {
                // As the f32 case above: only the order of the lerps differs.
                assert_close(&what, &got, &want, 1e-6, 1e-5);
            }
        }
    }

    #[test]
    fn four_outputs_at_a_time_give_the_same_bits() {
        // Each of main4's outputs is main's `value` at the same coordinates, so both
        // kernels must agree bit for bit: the frame's resize to the backbone and the
        // logits' to the frame, nearest, a thresholded one, and tokens of 4 channels.
        let mut rng = Rng::new(seed());
        let bilinear = |then, tokens| (Mode::Bilinear, ResizeOpt { then, tokens });
        let cases = [
            (
                [3, 720, 1280],
                (512, 512),
                bilinear(None, false),
                DType::F16,
            ),
            (
                [2, 128, 128],
                (720, 1280),
                bilinear(None, false),
                DType::F32,
            ),
            (
                [2, 13, 9],
                (7, 20),
                (Mode::Nearest, ResizeOpt::default()),
                DType::F16,
            ),
            (
                [2, 13, 9],
                (7, 20),
                bilinear(Some(Unary::SigmoidBelowHalf), false),
                DType::F32,
            ),
            (
                [8, 13, 9],
                (7, 17),
                bilinear(Some(Unary::Scale(-2.5)), true),
                DType::F16,
            ),
        ];
        for (shape, size, (mode, opt), out) in cases {
            let x = rng.tensor(&shape, 1.0, DType::F16);
            let one = resized(&x, size, (mode, out, opt), Some(false));
            let four = resized(&x, size, (mode, out, opt), Some(true));
            let what = format!("{mode:?} {opt:?} {shape:?} -> {size:?} {out:?}");
            assert_same_bits(&what, &four, &one);
        }
    }

    #[test]
    fn nearest_at_equal_size_is_identity() {
        let mut rng = Rng::new(seed());
        let x = check([3, 9, 14], (9, 14), Mode::Nearest, DType::F32, &mut rng);
        assert_eq!(resize_ref(&x, (9, 14), Mode::Nearest), x);
    }

    #[test]
    fn bilinear_reference_matches_pytorch_on_a_known_case() {
        // F.interpolate(torch.arange(4.).view(1,1,1,4), size=(1,8), mode="bilinear",
        // align_corners=False) = [0, .25, .75, 1.25, 1.75, 2.25, 2.75, 3].
        let x = HostTensor::new(&[1, 1, 4], vec![0.0, 1.0, 2.0, 3.0]);
        let y = resize_ref(&x, (1, 8), Mode::Bilinear);
        assert_eq!(y.data, vec![0.0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3.0]);
    }
}
