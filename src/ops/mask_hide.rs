//! The keys a Mask2Former decoder layer hides at the next level, straight from the mask
//! embedding and the mask features (`shaders/mask_hide.wgsl`): what the mask matmul, the
//! bilinear resize and `SigmoidBelowHalf` give, in one dispatch, without writing the
//! full-size logits.
//!
//! - `embed`: [Q, K] f32, 1 <= Q <= [`MAX_QUERIES`]. `features`: [K, H, W] f32.
//! - Output: [Q, Ho * Wo] f32: 1 where sigmoid(resize(embed @ features)) < 0.5, else 0.
//!
//! Each output's four taps are summed over k in order in f32, as the plain GEMM core sums
//! an element (the core the decoder's f32 mask matmul of at most 16 rows runs on), then
//! mixed as `resize` mixes them, so the output is that of the matmul then the resize.

use super::elementwise::{define_then, then_ref, Unary};
use super::matmul::matmul_ref;
use super::resize::{resize_to_ref, Mode, ResizeOpt, TAPS};
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::ops::activation::Activation;
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/mask_hide.wgsl");

/// Most queries the kernel holds (its accumulators are per query): the most rows with
/// which an f32 matmul runs on the plain core, whose sums the kernel repeats.
pub const MAX_QUERIES: usize = super::gemm::SKINNY_ROWS;

/// What the kernel applies to each resized logit.
const THEN: Unary = Unary::SigmoidBelowHalf;

/// The kernel, applying `then` to each resized logit (`None`: the logits themselves, for
/// the tests).
fn source(then: Option<Unary>) -> ShaderSource {
    let src = ShaderSource::new("mask_hide", "main", &[SHADER, TAPS]);
    define_then(src, then).u32("MAX_QUERIES", MAX_QUERIES as u32)
}

/// Both variants, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![source(Some(THEN)), source(None)]
}

/// Checks the shapes; returns (Q, K, H, W).
fn check(se: &[usize], sf: &[usize], size: (usize, usize)) -> Result<[usize; 4]> {
    let ok = se.len() == 2
        && sf.len() == 3
        && se[1] == sf[0]
        && se[1] > 0
        && (1..=MAX_QUERIES).contains(&se[0])
        && sf[1] * sf[2] > 0
        && size.0 * size.1 > 0;
    if !ok {
        return Err(shape_err(
            "mask_hide",
            format!(
                "embed {se:?} and features {sf:?} must be [Q, K] and [K, H, W], \
                 1 <= Q <= {MAX_QUERIES}, and the size {size:?} non-empty"
            ),
        ));
    }
    Ok([se[0], se[1], sf[1], sf[2]])
}

/// Records the hidden keys at `size` (Ho, Wo); see the module doc.
pub fn mask_hide(
    pb: &mut PlanBuilder,
    embed: TensorId,
    features: TensorId,
    size: (usize, usize),
) -> Result<TensorId> {
    record(pb, embed, features, size, Some(THEN))
}

/// [`mask_hide`] with `then` in place of the threshold.
fn record(
    pb: &mut PlanBuilder,
    embed: TensorId,
    features: TensorId,
    size: (usize, usize),
    then: Option<Unary>,
) -> Result<TensorId> {
    let [q, k, h, w] = check(pb.shape(embed), pb.shape(features), size)?;
    if pb.dtype(embed) != DType::F32 || pb.dtype(features) != DType::F32 {
        return Err(shape_err("mask_hide", "embed and features must be f32"));
    }
    let label = format!("mask_hide({}, {})", pb.short(embed), pb.short(features));
    let pixels = size.0 * size.1;
    let out = pb.temp(&label, &[q, pixels], DType::F32);
    let params = [q, k, h, w, size.0, size.1].map(|v| v as u32).to_vec();
    let binds = vec![
        Bind::Params(params),
        Bind::Read(embed),
        Bind::Read(features),
        Bind::Write(out),
    ];
    let groups = grid_1d(pb.ctx(), (pixels as u32).div_ceil(WG_1D));
    pb.dispatch(&label, source(then), binds, groups)?;
    Ok(out)
}

/// The resized logits [Q, Ho, Wo] before the threshold, from the matmul and resize
/// references.
pub fn resized_logits_ref(
    embed: &HostTensor,
    features: &HostTensor,
    size: (usize, usize),
) -> Result<HostTensor> {
    let [q, k, h, w] = check(&embed.shape, &features.shape, size)?;
    let flat = HostTensor::new(&[k, h * w], features.data.clone());
    let logits = matmul_ref(embed, &flat, false, None, Activation::None, None);
    let logits = HostTensor::new(&[q, h, w], logits.data);
    Ok(resize_to_ref(
        &logits,
        size,
        Mode::Bilinear,
        ResizeOpt::default(),
    ))
}

/// CPU reference of [`mask_hide`].
pub fn mask_hide_ref(
    embed: &HostTensor,
    features: &HostTensor,
    size: (usize, usize),
) -> Result<HostTensor> {
    let l = resized_logits_ref(embed, features, size)?;
    let hidden = then_ref(l, Some(THEN));
    Ok(HostTensor::new(
        &[hidden.shape[0], size.0 * size.1],
        hidden.data,
    ))
}

#[cfg(test)]
#[path = "mask_hide_tests.rs"]
mod tests;
