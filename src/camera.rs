//! Frames from the buffers camera drivers deliver, borrowed, with their row strides:
//! interleaved RGB8 or BGR8 colour, depth as u16 with a scale or as f32 metres, or a
//! 16-bit normal map. Everything is checked (sizes, strides, buffer lengths,
//! intrinsics) before a [`Frame`] is made, and a bad buffer is an [`Error::Input`]
//! naming what is wrong.
//!
//! ```
//! use otdrive::camera::{Color, Depth, DepthUnit, Normals, PixelFormat};
//! use otdrive::ops::d2nt::{Intrinsics, Version};
//! let (w, h) = (4, 2);
//! let bgr = vec![128u8; w * 3 * h];
//! let depth = vec![256u16 * 5; w * h]; // 5 m in ORFD's units
//! let color = Color { data: &bgr, width: w, height: h, stride: w * 3, format: PixelFormat::Bgr8 };
//! let depth = Depth::U16 { data: &depth, stride: w, unit: DepthUnit::Orfd };
//! let k = Intrinsics { fx: 3.0, fy: 3.0, u0: 2.0, v0: 1.0 };
//! let frame = otdrive::camera::frame(&color, &Normals::Depth { depth, intrinsics: k, version: Version::V3 })?;
//! assert_eq!(frame.size()?, (2, 4));
//! # Ok::<(), otdrive::Error>(())
//! ```

#![warn(missing_docs)]

use crate::error::{Error, Result};
use crate::model::frame::{Frame, NormalSource};
use crate::ops::d2nt::{Intrinsics, Version};
use crate::tensor::HostTensor;

/// Byte order of an interleaved 8-bit colour pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    /// Red, green, blue.
    Rgb8,
    /// OpenCV's and many camera drivers' order.
    Bgr8,
}

/// An interleaved 8-bit colour image: row `r` starts at byte `r * stride`, pixel `c` of
/// it at `3 * c` from there.
#[derive(Clone, Copy, Debug)]
pub struct Color<'a> {
    /// The pixels: `height` rows `stride` bytes apart, at least
    /// `(height - 1) * stride + 3 * width` bytes.
    pub data: &'a [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes from one row to the next, at least `3 * width`.
    pub stride: usize,
    /// Byte order of each pixel.
    pub format: PixelFormat,
}

/// What one unit of a u16 depth map is.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DepthUnit {
    /// ORFD's PNGs: 1/256 m.
    Orfd,
    /// Millimetres, as most RGB-D drivers give (ROS's `16UC1`).
    Millimetres,
    /// Any other: this many metres per unit (finite, > 0).
    Metres(f32),
}

impl DepthUnit {
    fn metres(self) -> f32 {
        match self {
            DepthUnit::Orfd => 1.0 / 256.0,
            DepthUnit::Millimetres => 1e-3,
            DepthUnit::Metres(m) => m,
        }
    }
}

/// A depth map of the colour image's size; 0 means no measurement. Strides count
/// elements, not bytes.
#[derive(Clone, Copy, Debug)]
pub enum Depth<'a> {
    /// Integer depth, `unit` per step.
    U16 {
        /// The colour image's `height` rows of `width` values, `stride` elements apart.
        data: &'a [u16],
        /// Elements from one row to the next, at least the colour image's width.
        stride: usize,
        /// What one step of `data` is.
        unit: DepthUnit,
    },
    /// Metres; NaN, infinities and values <= 0 are taken as no measurement (ROS's
    /// `32FC1` marks missing returns with NaN).
    F32 {
        /// The colour image's `height` rows of `width` values, `stride` elements apart.
        data: &'a [f32],
        /// Elements from one row to the next, at least the colour image's width.
        stride: usize,
    },
}

/// Where the frame's surface normals come from.
#[derive(Clone, Copy, Debug)]
pub enum Normals<'a> {
    /// Depth, turned into normals by D2NT on the GPU.
    Depth {
        /// The depth map, of the colour image's size.
        depth: Depth<'a>,
        /// The camera's pinhole intrinsics in pixels: finite, `fx` and `fy` > 0.
        intrinsics: Intrinsics,
        /// Which D2NT variant turns depth into normals.
        version: Version,
    },
    /// A normal map as ORFD's 16-bit PNGs hold it: interleaved x, y, z in 0..65535,
    /// `stride` elements from one row to the next.
    Map {
        /// x, y, z per pixel: the colour image's `height` rows of `3 * width` values,
        /// `stride` elements apart.
        data: &'a [u16],
        /// Elements from one row to the next, at least `3 * width`.
        stride: usize,
    },
}

fn bad(what: String) -> Error {
    Error::Input(what)
}

/// The elements that `rows` (> 0) rows of `row` elements `stride` apart span:
/// `(rows - 1) * stride + row`; an error if the stride is shorter than a row or the
/// span overflows.
pub fn row_span(what: &str, rows: usize, row: usize, stride: usize) -> Result<usize> {
    if stride < row {
        return Err(bad(format!(
            "{what}: stride {stride} is shorter than a row of {row}"
        )));
    }
    (rows - 1)
        .checked_mul(stride)
        .and_then(|n| n.checked_add(row))
        .ok_or_else(|| bad(format!("{what}: {rows} rows of stride {stride} overflow")))
}

/// Checks that a buffer of `len` elements holds `rows` rows of `row` elements `stride`
/// apart.
fn check_rows(what: &str, len: usize, rows: usize, row: usize, stride: usize) -> Result<()> {
    let need = row_span(what, rows, row, stride)?;
    if len < need {
        return Err(bad(format!(
            "{what}: {len} elements, but {rows} rows of {row} at stride {stride} need {need}"
        )));
    }
    Ok(())
}

/// Checks intrinsics a camera gives: finite, focal lengths > 0.
pub fn check_intrinsics(k: &Intrinsics) -> Result<()> {
    let all = [k.fx, k.fy, k.u0, k.v0];
    if !all.iter().all(|v| v.is_finite()) || k.fx <= 0.0 || k.fy <= 0.0 {
        return Err(bad(format!(
            "intrinsics {k:?}: fx, fy, u0, v0 must be finite and fx, fy > 0"
        )));
    }
    Ok(())
}

/// The rows of a strided buffer, `row` elements each, mapped through `f` into one
/// packed vector.
fn packed<T: Copy>(
    data: &[T],
    rows: usize,
    row: usize,
    stride: usize,
    f: impl Fn(T) -> f32,
) -> Vec<f32> {
    (0..rows)
        .flat_map(|r| data[r * stride..r * stride + row].iter().map(|&x| f(x)))
        .collect()
}

/// The colour image as the engine's RGB tensor [H, W, 3] (0..255).
pub fn rgb(c: &Color) -> Result<HostTensor> {
    if c.width == 0 || c.height == 0 {
        return Err(bad(format!("colour image {}x{}: empty", c.width, c.height)));
    }
    check_rows(
        "colour image",
        c.data.len(),
        c.height,
        3 * c.width,
        c.stride,
    )?;
    let mut v = packed(c.data, c.height, 3 * c.width, c.stride, f32::from);
    if c.format == PixelFormat::Bgr8 {
        v.chunks_exact_mut(3).for_each(|px| px.swap(0, 2));
    }
    Ok(HostTensor::new(&[c.height, c.width, 3], v))
}

/// A frame from a colour image and its normals' source, both `color`'s size.
pub fn frame(color: &Color, normals: &Normals) -> Result<Frame> {
    let rgb = rgb(color)?;
    let (h, w) = (color.height, color.width);
    let normal = match *normals {
        Normals::Depth {
            depth,
            intrinsics,
            version,
        } => {
            check_intrinsics(&intrinsics)?;
            let values = match depth {
                Depth::U16 { data, stride, unit } => {
                    let m = unit.metres();
                    if !m.is_finite() || m <= 0.0 {
                        return Err(bad(format!("depth unit of {m} m: must be finite and > 0")));
                    }
                    check_rows("depth", data.len(), h, w, stride)?;
                    packed(data, h, w, stride, |d| d as f32 * m)
                }
                Depth::F32 { data, stride } => {
                    check_rows("depth", data.len(), h, w, stride)?;
                    let known = |d: f32| if d.is_finite() && d > 0.0 { d } else { 0.0 };
                    packed(data, h, w, stride, known)
                }
            };
            NormalSource::Depth {
                depth: HostTensor::new(&[h, w], values),
                intrinsics,
                version,
            }
        }
        Normals::Map { data, stride } => {
            check_rows("normal map", data.len(), h, 3 * w, stride)?;
            let v = packed(data, h, 3 * w, stride, f32::from);
            NormalSource::Png(HostTensor::new(&[h, w, 3], v))
        }
    };
    Ok(Frame { rgb, normal })
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics {
        fx: 2.0,
        fy: 2.0,
        u0: 1.0,
        v0: 1.0,
    };

    fn depth_of(d: Depth) -> Result<Frame> {
        let px = [0u8; 2 * 8];
        let c = Color {
            data: &px,
            width: 2,
            height: 2,
            stride: 8,
            format: PixelFormat::Rgb8,
        };
        frame(
            &c,
            &Normals::Depth {
                depth: d,
                intrinsics: K,
                version: Version::V3,
            },
        )
    }

    fn err_of<T: std::fmt::Debug>(r: Result<T>) -> String {
        match r.unwrap_err() {
            Error::Input(m) => m,
            e => panic!("not Error::Input: {e:?}"),
        }
    }

    #[test]
    fn strided_bgr_rows_become_packed_rgb() {
        // Two rows of two pixels, 2 bytes of padding after each row.
        let px = [1, 2, 3, 4, 5, 6, 99, 99, 7, 8, 9, 10, 11, 12, 99, 99];
        let c = Color {
            data: &px,
            width: 2,
            height: 2,
            stride: 8,
            format: PixelFormat::Bgr8,
        };
        let t = rgb(&c).unwrap();
        assert_eq!(t.shape, [2, 2, 3]);
        let want = [3, 2, 1, 6, 5, 4, 9, 8, 7, 12, 11, 10].map(|v| v as f32);
        assert_eq!(t.data, want);
        let c = Color {
            format: PixelFormat::Rgb8,
            ..c
        };
        assert_eq!(rgb(&c).unwrap().data[..3], [1.0, 2.0, 3.0]);
    }

    #[test]
    fn depth_units_and_missing_values() {
        let u = [256u16, 512, 0, 1000];
        let f = depth_of(Depth::U16 {
            data: &u,
            stride: 2,
            unit: DepthUnit::Orfd,
        })
        .unwrap();
        let NormalSource::Depth { depth, .. } = &f.normal else {
            unreachable!()
        };
        assert_eq!(depth.data, [1.0, 2.0, 0.0, 1000.0 / 256.0]);
        let f = depth_of(Depth::U16 {
            data: &u,
            stride: 2,
            unit: DepthUnit::Millimetres,
        })
        .unwrap();
        let NormalSource::Depth { depth, .. } = &f.normal else {
            unreachable!()
        };
        assert_eq!(depth.data[3], 1.0);
        // f32 metres, strided by 3: NaN, infinity and negatives are no measurement.
        let m = [f32::NAN, 2.5, -7.0, f32::INFINITY, -1.0, 9.0];
        let f = depth_of(Depth::F32 {
            data: &m,
            stride: 3,
        })
        .unwrap();
        let NormalSource::Depth { depth, .. } = &f.normal else {
            unreachable!()
        };
        assert_eq!(depth.data, [0.0, 2.5, 0.0, 0.0]);
    }

    #[test]
    fn bad_buffers_and_intrinsics_are_input_errors_naming_the_problem() {
        let px = [0u8; 12];
        let color = |width, height, stride| Color {
            data: &px,
            width,
            height,
            stride,
            format: PixelFormat::Rgb8,
        };
        assert!(err_of(rgb(&color(0, 2, 6))).contains("empty"));
        assert!(err_of(rgb(&color(2, 2, 5))).contains("stride 5 is shorter than a row of 6"));
        assert!(err_of(rgb(&color(2, 3, 6))).contains("12 elements, but 3 rows"));
        assert!(err_of(rgb(&color(2, usize::MAX, 6))).contains("overflow"));
        let short = [0u16; 3];
        let m = err_of(depth_of(Depth::U16 {
            data: &short,
            stride: 2,
            unit: DepthUnit::Orfd,
        }));
        assert!(m.starts_with("depth: 3 elements"), "{m}");
        let four = [1u16; 4];
        for unit in [0.0, -1.0, f32::NAN] {
            let m = err_of(depth_of(Depth::U16 {
                data: &four,
                stride: 2,
                unit: DepthUnit::Metres(unit),
            }));
            assert!(m.contains("depth unit"), "{m}");
        }
        for k in [
            Intrinsics { fx: 0.0, ..K },
            Intrinsics { fy: -2.0, ..K },
            Intrinsics { fx: f32::NAN, ..K },
            Intrinsics {
                u0: f32::INFINITY,
                ..K
            },
        ] {
            let m = err_of(check_intrinsics(&k));
            assert!(m.contains("fx, fy > 0"), "{m}");
        }
        let map = [0u16; 11];
        let m = err_of(frame(
            &color(2, 2, 6),
            &Normals::Map {
                data: &map,
                stride: 6,
            },
        ));
        assert!(m.starts_with("normal map: 11 elements"), "{m}");
    }
}
