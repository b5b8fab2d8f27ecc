//! The C structs into the engine's frames: options into the template an engine is
//! built for, and a frame's raw buffers (range-checked enums, strided spans) into a
//! `Frame` through `camera::frame`.

use super::boundary::{invalid, non_null};
use super::types::{OtdriveFrame, OtdriveNormals, OtdriveOptions};
use crate::camera::{self, Color, Depth, DepthUnit, Normals, PixelFormat};
use crate::model::frame::{Frame, NormalSource};
use crate::ops::d2nt::{Intrinsics, Version};
use crate::tensor::HostTensor;

/// The slice of a strided buffer that `rows` rows of `row` elements `stride` apart span.
///
/// # Safety
/// `p` must point to at least that many readable elements.
pub(super) unsafe fn span<'a, T>(
    p: *const T,
    rows: usize,
    row: usize,
    stride: usize,
    what: &str,
) -> crate::Result<&'a [T]> {
    non_null(p, what)?;
    let len = camera::row_span(what, rows, row, stride)?;
    Ok(std::slice::from_raw_parts(p, len))
}

/// The enum fields arrive as plain integers (a C caller may pass any); each is decoded
/// here, and a value out of range is an error naming the field.
pub(super) fn decode<T: Copy>(what: &str, v: u32, values: &[T]) -> crate::Result<T> {
    values.get(v as usize).copied().ok_or_else(|| {
        invalid(format!(
            "{what} is {v}; it takes 0..{} (see otdrive.h)",
            values.len() - 1
        ))
    })
}

pub(super) fn normals_of(o: &OtdriveOptions) -> crate::Result<OtdriveNormals> {
    let all = [OtdriveNormals::Depth, OtdriveNormals::NormalMap];
    decode("options.normals", o.normals, &all)
}

pub(super) fn version_of(o: &OtdriveOptions) -> crate::Result<Version> {
    decode(
        "options.d2nt",
        o.d2nt,
        &[Version::Basic, Version::V2, Version::V3],
    )
}

pub(super) fn intrinsics(o: &OtdriveOptions) -> Intrinsics {
    Intrinsics {
        fx: o.fx,
        fy: o.fy,
        u0: o.cx,
        v0: o.cy,
    }
}

/// A frame of `o`'s size and source, zero everywhere: what the engine is built for.
pub(super) fn template(o: &OtdriveOptions) -> crate::Result<Frame> {
    let (h, w) = (o.height as usize, o.width as usize);
    if h == 0 || w == 0 {
        return Err(invalid(format!("options: a frame of {w}x{h}")));
    }
    let normal = match normals_of(o)? {
        OtdriveNormals::Depth => {
            let k = intrinsics(o);
            camera::check_intrinsics(&k)?;
            NormalSource::Depth {
                depth: HostTensor::new(&[h, w], vec![0.0; h * w]),
                intrinsics: k,
                version: version_of(o)?,
            }
        }
        OtdriveNormals::NormalMap => {
            NormalSource::Png(HostTensor::new(&[h, w, 3], vec![0.0; h * w * 3]))
        }
    };
    Ok(Frame {
        rgb: HostTensor::new(&[h, w, 3], vec![0.0; h * w * 3]),
        normal,
    })
}

/// The engine's frame from the caller's buffers.
///
/// # Safety
/// The pointers in `f` must span the rows their strides and the engine's size imply.
pub(super) unsafe fn frame(o: &OtdriveOptions, f: *const OtdriveFrame) -> crate::Result<Frame> {
    non_null(f, "frame")?;
    let f = &*f;
    if (f.width, f.height) != (o.width, o.height) {
        return Err(invalid(format!(
            "a frame of {}x{} for an engine built for {}x{}",
            f.width, f.height, o.width, o.height
        )));
    }
    let (h, w) = (o.height as usize, o.width as usize);
    let color = Color {
        data: span(f.color, h, 3 * w, f.color_stride, "frame.color")?,
        width: w,
        height: h,
        stride: f.color_stride,
        format: decode(
            "frame.color_format",
            f.color_format,
            &[PixelFormat::Rgb8, PixelFormat::Bgr8],
        )?,
    };
    let normals = match normals_of(o)? {
        OtdriveNormals::Depth => {
            let stride = f.depth_stride;
            // OtdriveDepthFormat in order: u16 in either unit, or f32 metres (None).
            let units = [Some(DepthUnit::Orfd), Some(DepthUnit::Millimetres), None];
            let depth = match decode("frame.depth_format", f.depth_format, &units)? {
                Some(unit) => Depth::U16 {
                    data: span(f.depth as *const u16, h, w, stride, "frame.depth")?,
                    stride,
                    unit,
                },
                None => Depth::F32 {
                    data: span(f.depth as *const f32, h, w, stride, "frame.depth")?,
                    stride,
                },
            };
            Normals::Depth {
                depth,
                intrinsics: intrinsics(o),
                version: version_of(o)?,
            }
        }
        OtdriveNormals::NormalMap => Normals::Map {
            data: span(f.normals, h, 3 * w, f.normals_stride, "frame.normals")?,
            stride: f.normals_stride,
        },
    };
    camera::frame(&color, &normals)
}
