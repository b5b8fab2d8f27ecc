//! The network's inputs from a camera frame of any size (DESIGN §1 step 1), on the GPU.
//!
//! - [`rgb`]: `x` [H0, W0, 3] 0..255 (RGB) -> [3, S, S] f16: bilinear resize as OpenCV's
//!   INTER_LINEAR (half-pixel centres, edges clamped, no antialiasing), rounded and
//!   clamped to whole grey levels as the reference's uint8 result is, then CLIP's
//!   `(v - mean) / std`. OpenCV's fixed-point weights may round a value one grey level
//!   the other way.
//! - [`normal`]: nearest resize (`src = floor(dst * H0 / S)`) of either a 16-bit normal
//!   PNG [H0, W0, 3] (tensor channel c = PNG channel 2 - c, / 65535) or D2NT's encoded map
//!   [3, H0, W0] (already in tensor order and [0, 1]).

use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/preprocess.wgsl");

/// Layout of a normal map handed to [`normal`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormalLayout {
    /// A 16-bit PNG as decoded: [H0, W0, 3], values 0..65535.
    Png,
    /// D2NT's output: [3, H0, W0] in [0, 1], channels in tensor order.
    Encoded,
}

fn source(entry: &'static str, swap: bool, tx: DType) -> ShaderSource {
    ShaderSource::new("preprocess", entry, &[SHADER])
        .bool("HWC_SWAP", swap)
        .alias("TX", tx.wgsl())
}

/// Every variant, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for t in [DType::F16, DType::F32] {
        v.push(source("rgb", false, t));
        v.push(source("normal", true, t));
        v.push(source("normal", false, t));
    }
    v
}

fn dims(shape: &[usize], layout: NormalLayout) -> Option<(usize, usize)> {
    match (layout, shape) {
        (NormalLayout::Png, &[h, w, 3]) | (NormalLayout::Encoded, &[3, h, w]) if h * w > 0 => {
            Some((h, w))
        }
        _ => None,
    }
}

fn params(h0: usize, w0: usize, s: usize, scale: f32, mean: [f32; 3], std: [f32; 3]) -> Bind {
    let mut p = vec![h0 as u32, w0 as u32, s as u32, scale.to_bits()];
    p.extend(mean.iter().map(|m| m.to_bits()));
    p.push(0);
    p.extend(std.iter().map(|v| (1.0 / v).to_bits()));
    p.push(0);
    Bind::Params(p)
}

fn record(
    pb: &mut PlanBuilder,
    src: ShaderSource,
    x: TensorId,
    p: Bind,
    s: usize,
    what: &str,
) -> Result<TensorId> {
    let label = format!("preprocess {what}({})", pb.short(x));
    let y = pb.temp(&label, &[3, s, s], DType::F16);
    let groups = grid_1d(pb.ctx(), ((3 * s * s) as u32).div_ceil(WG_1D));
    pb.dispatch(&label, src, vec![p, Bind::Read(x), Bind::Write(y)], groups)?;
    Ok(y)
}

/// Records the RGB input: `x` [H0, W0, 3] -> [3, s, s] f16.
pub fn rgb(
    pb: &mut PlanBuilder,
    x: TensorId,
    s: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Result<TensorId> {
    let Some((h0, w0)) = dims(pb.shape(x), NormalLayout::Png) else {
        return Err(shape_err(
            "preprocess",
            format!("rgb {:?} must be [H0, W0, 3]", pb.shape(x)),
        ));
    };
    let src = source("rgb", false, pb.dtype(x));
    record(pb, src, x, params(h0, w0, s, 1.0, mean, std), s, "rgb")
}

/// Records the normal input from `x` of `layout` -> [3, s, s] f16.
pub fn normal(
    pb: &mut PlanBuilder,
    x: TensorId,
    s: usize,
    layout: NormalLayout,
) -> Result<TensorId> {
    let Some((h0, w0)) = dims(pb.shape(x), layout) else {
        return Err(shape_err(
            "preprocess",
            format!("normal {:?} does not fit layout {layout:?}", pb.shape(x)),
        ));
    };
    let png = layout == NormalLayout::Png;
    let scale = if png { 1.0 / 65535.0 } else { 1.0 };
    let src = source("normal", png, pb.dtype(x));
    record(
        pb,
        src,
        x,
        params(h0, w0, s, scale, [0.0; 3], [1.0; 3]),
        s,
        "normal",
    )
}

/// First tap and second-tap weight of output index `d` (half-pixel, clamped at 0).
fn tap(d: usize, n_in: usize, s: usize) -> (usize, f32) {
    let f = ((d as f32 + 0.5) * n_in as f32 / s as f32 - 0.5).max(0.0);
    (f.floor() as usize, f - f.floor())
}

/// CPU reference of [`rgb`] (f32 result, before the f16 store).
pub fn rgb_ref(x: &HostTensor, s: usize, mean: [f32; 3], std: [f32; 3]) -> HostTensor {
    let (h0, w0) = (x.shape[0], x.shape[1]);
    let at = |r: usize, c: usize, ch: usize| x.data[(r * w0 + c) * 3 + ch];
    let mut y = vec![0f32; 3 * s * s];
    for ch in 0..3 {
        for dy in 0..s {
            let (y0, wy) = tap(dy, h0, s);
            let y1 = (y0 + 1).min(h0 - 1);
            for dx in 0..s {
                let (x0, wx) = tap(dx, w0, s);
                let x1 = (x0 + 1).min(w0 - 1);
                let top = at(y0, x0, ch) * (1.0 - wx) + at(y0, x1, ch) * wx;
                let bottom = at(y1, x0, ch) * (1.0 - wx) + at(y1, x1, ch) * wx;
                let v = (top * (1.0 - wy) + bottom * wy + 0.5)
                    .floor()
                    .clamp(0.0, 255.0);
                y[(ch * s + dy) * s + dx] = (v - mean[ch]) * (1.0 / std[ch]);
            }
        }
    }
    HostTensor::new(&[3, s, s], y)
}

/// CPU reference of [`normal`].
pub fn normal_ref(x: &HostTensor, s: usize, layout: NormalLayout) -> HostTensor {
    let (h0, w0) = dims(&x.shape, layout).expect("normal_ref: shape fits the layout");
    let mut y = vec![0f32; 3 * s * s];
    for ch in 0..3 {
        for dy in 0..s {
            let sy = dy * h0 / s;
            for dx in 0..s {
                let sx = dx * w0 / s;
                y[(ch * s + dy) * s + dx] = match layout {
                    NormalLayout::Png => x.data[(sy * w0 + sx) * 3 + 2 - ch] * (1.0 / 65535.0),
                    NormalLayout::Encoded => x.data[(ch * h0 + sy) * w0 + sx],
                };
            }
        }
    }
    HostTensor::new(&[3, s, s], y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    fn run(
        x: &HostTensor,
        dtype: DType,
        f: impl Fn(&mut PlanBuilder, TensorId) -> TensorId,
    ) -> HostTensor {
        let mut pb = PlanBuilder::new(gpu());
        let xi = pb.input("x", &x.shape, dtype);
        let y = f(&mut pb, xi);
        pb.keep(y);
        let plan = pb.finish().unwrap();
        run_plan(&plan, &[(xi, x)], y)
    }

    fn image(rng: &mut Rng, h: usize, w: usize, max: f32) -> HostTensor {
        HostTensor::new(
            &[h, w, 3],
            (0..h * w * 3)
                .map(|_| (rng.uniform() * max).floor())
                .collect(),
        )
    }

    #[test]
    fn rgb_matches_reference_from_orfd_and_odd_frames() {
        let c = Config::eva02_b16_512();
        let mut rng = Rng::new(seed());
        // ORFD's 1280x720 to 512; an odd upscale; and the identity size.
        for (h, w, s) in [(720, 1280, 512), (37, 50, 64), (128, 128, 128)] {
            let x = image(&mut rng, h, w, 256.0);
            let got = run(&x, DType::F16, |pb, xi| {
                rgb(pb, xi, s, c.rgb_mean, c.rgb_std).unwrap()
            });
            let want = rgb_ref(&x, s, c.rgb_mean, c.rgb_std);
            // The same whole grey levels (a rounding tie may go either way, one level is
            // 1 / (0.27 * 255) = 0.015 here), then an f16 store (2^-11 relative).
            let s_ = assert_close(&format!("rgb {h}x{w} -> {s}"), &got, &want, 1e-3, 0.016);
            if h == s && w == s {
                // The identity resize is exact: every value a normalised input grey level.
                assert!(s_.max_abs < 4e-3, "identity: {}", s_.max_abs);
            }
        }
    }

    #[test]
    fn normal_png_and_d2nt_maps_match_reference() {
        let mut rng = Rng::new(seed());
        let png = image(&mut rng, 720, 1280, 65536.0);
        let got = run(&png, DType::F32, |pb, xi| {
            normal(pb, xi, 512, NormalLayout::Png).unwrap()
        });
        let want = normal_ref(&png, 512, NormalLayout::Png);
        // Nearest picks the same pixel; only the f16 store rounds.
        assert_close("normal png", &got, &want, 1e-3, 5e-4);
        // Channel order: tensor channel 0 is the PNG's channel 2.
        assert_eq!(want.data[0], png.data[2] / 65535.0);
        let enc = HostTensor::new(
            &[3, 45, 70],
            (0..3 * 45 * 70).map(|_| rng.uniform()).collect(),
        );
        let got = run(&enc, DType::F32, |pb, xi| {
            normal(pb, xi, 32, NormalLayout::Encoded).unwrap()
        });
        assert_close(
            "normal d2nt",
            &got,
            &normal_ref(&enc, 32, NormalLayout::Encoded),
            1e-3,
            5e-4,
        );
    }

    #[test]
    fn wrong_layouts_are_errors() {
        let mut pb = PlanBuilder::new(gpu());
        let x = pb.input("x", &[3, 10, 10], DType::F32);
        let e = normal(&mut pb, x, 8, NormalLayout::Png)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("preprocess:"), "{e}");
        assert!(rgb(&mut pb, x, 8, [0.0; 3], [1.0; 3]).is_err());
    }
}
