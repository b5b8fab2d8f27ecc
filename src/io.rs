//! Frames from and results to image files, in ORFD's formats.
//!
//! - RGB: any 8-bit PNG (grey, RGB, RGBA: converted to RGB).
//! - Normals: a 16-bit PNG as ORFD ships them (8-bit ones are widened by 257).
//! - Depth: a 16-bit grey PNG of metres x 256, 0 = unknown.

use std::path::{Path, PathBuf};

use image::{GrayImage, ImageBuffer, Rgb, RgbImage};

use crate::engine::Output;
use crate::error::{Error, Result};
use crate::model::frame::{Frame, NormalSource};
use crate::ops::d2nt::{Intrinsics, Version};
use crate::tensor::HostTensor;

/// Where a frame's normals come from, as files.
#[derive(Clone, Debug)]
pub enum NormalFiles {
    /// A 16-bit normal PNG.
    Png(PathBuf),
    /// A depth PNG and its calibration text, turned into normals by D2NT `version`.
    Depth {
        depth: PathBuf,
        calib: PathBuf,
        version: Version,
    },
}

/// A frame from its RGB PNG and normal files, sizes checked; errors name the file.
pub fn load_frame(rgb: &Path, normals: &NormalFiles) -> Result<Frame> {
    let rgb_image = load_rgb(rgb)?;
    let normal = match normals {
        NormalFiles::Png(p) => NormalSource::Png(load_normal_png(p)?),
        NormalFiles::Depth {
            depth,
            calib,
            version,
        } => {
            let err = |e: &dyn std::fmt::Display| Error::Io(format!("{}: {e}", calib.display()));
            let text = std::fs::read_to_string(calib).map_err(|e| err(&e))?;
            NormalSource::Depth {
                depth: load_depth_png(depth)?,
                intrinsics: Intrinsics::from_calib(&text).map_err(|e| err(&e))?,
                version: *version,
            }
        }
    };
    let f = Frame {
        rgb: rgb_image,
        normal,
    };
    f.size()
        .map_err(|e| Error::Io(format!("{}: {e}", rgb.display())))?;
    Ok(f)
}

fn open(path: &Path) -> Result<image::DynamicImage> {
    image::open(path).map_err(|e| Error::Io(format!("{}: {e}", path.display())))
}

/// An RGB frame [H, W, 3] with 0..255 values.
pub fn load_rgb(path: &Path) -> Result<HostTensor> {
    let img = open(path)?.to_rgb8();
    let (w, h) = img.dimensions();
    let data = img.into_raw().into_iter().map(f32::from).collect();
    Ok(HostTensor::new(&[h as usize, w as usize, 3], data))
}

/// A normal PNG [H, W, 3] with 0..65535 values, in the file's channel order.
pub fn load_normal_png(path: &Path) -> Result<HostTensor> {
    let img = open(path)?.to_rgb16();
    let (w, h) = img.dimensions();
    let data = img.into_raw().into_iter().map(f32::from).collect();
    Ok(HostTensor::new(&[h as usize, w as usize, 3], data))
}

/// A depth map [H, W] in metres from ORFD's 16-bit PNG (value / 256; 0 stays unknown).
pub fn load_depth_png(path: &Path) -> Result<HostTensor> {
    let img = open(path)?;
    let image::DynamicImage::ImageLuma16(g) = img else {
        return Err(Error::Io(format!(
            "{}: a depth map must be a 16-bit grey PNG (metres x 256), got {:?}",
            path.display(),
            img.color()
        )));
    };
    let (w, h) = g.dimensions();
    let data = g
        .into_raw()
        .into_iter()
        .map(|v| f32::from(v) / 256.0)
        .collect();
    Ok(HostTensor::new(&[h as usize, w as usize], data))
}

/// Writes `bytes` to `path` through a temporary file in the same folder, renamed into
/// place: a failed or interrupted write leaves the old file or none, never part of one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let err = |e: &dyn std::fmt::Display| Error::Io(format!("{}: {e}", path.display()));
    let name = path.file_name().ok_or_else(|| err(&"not a file name"))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    std::fs::write(&tmp, bytes).map_err(|e| err(&e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        err(&e)
    })
}

/// Encodes `img` as PNG and writes it with [`write_atomic`].
fn save<P, C>(img: &ImageBuffer<P, C>, path: &Path) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| Error::Io(format!("{}: {e}", path.display())))?;
    write_atomic(path, &png)
}

/// The traversable decision as a mono8 PNG: 255 where channel 1 > channel 0, else 0.
pub fn save_decision_png(out: &Output, path: &Path) -> Result<()> {
    let (h, w) = (out.prob.shape[1], out.prob.shape[2]);
    let img = GrayImage::from_fn(w as u32, h as u32, |x, y| {
        image::Luma([if out.traversable(y as usize * w + x as usize) {
            255
        } else {
            0
        }])
    });
    save(&img, path)
}

/// The traversable probability (channel 1) as an 8-bit grey PNG.
pub fn save_mask_png(out: &Output, path: &Path) -> Result<()> {
    let (h, w) = (out.prob.shape[1], out.prob.shape[2]);
    let p = &out.prob.data[h * w..];
    let img = GrayImage::from_fn(w as u32, h as u32, |x, y| {
        let v = p[y as usize * w + x as usize];
        image::Luma([(v.clamp(0.0, 1.0) * 255.0).round() as u8])
    });
    save(&img, path)
}

/// The RGB frame with the traversable area (channel 1 > channel 0) tinted green.
pub fn save_overlay_png(rgb: &HostTensor, out: &Output, path: &Path) -> Result<()> {
    let (h, w) = (rgb.shape[0], rgb.shape[1]);
    let img: RgbImage = ImageBuffer::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        let px = [rgb.data[3 * i], rgb.data[3 * i + 1], rgb.data[3 * i + 2]];
        let tint = if out.traversable(i) {
            [0.0, 255.0, 0.0]
        } else {
            px
        };
        Rgb(std::array::from_fn(|c| {
            (0.55 * px[c] + 0.45 * tint[c]).round() as u8
        }))
    });
    save(&img, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_png_round_trips_metres_and_rejects_8_bit() {
        let dir = crate::testing::scratch_dir("io");
        let p16 = dir.join("d16.png");
        let raw: Vec<u16> = vec![0, 256, 512, 65535, 3840, 1];
        ImageBuffer::<image::Luma<u16>, _>::from_raw(3, 2, raw)
            .unwrap()
            .save(&p16)
            .unwrap();
        let d = load_depth_png(&p16).unwrap();
        assert_eq!(d.shape, [2, 3]);
        assert_eq!(d.data, [0.0, 1.0, 2.0, 65535.0 / 256.0, 15.0, 1.0 / 256.0]);
        let p8 = dir.join("d8.png");
        GrayImage::new(3, 2).save(&p8).unwrap();
        let e = load_depth_png(&p8).unwrap_err().to_string();
        assert!(e.contains("16-bit grey"), "{e}");
        assert!(load_rgb(&dir.join("missing.png"))
            .unwrap_err()
            .to_string()
            .contains("missing.png"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
