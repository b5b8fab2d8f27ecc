//! Frames from and results to image files, in ORFD's formats.
//!
//! - RGB: any 8-bit PNG (grey, RGB, RGBA: converted to RGB).
//! - Normals: a 16-bit PNG as ORFD ships them (8-bit ones are widened by 257).
//! - Depth: a 16-bit grey PNG of metres x 256, 0 = unknown.

use std::path::{Path, PathBuf};

use image::{GrayImage, ImageBuffer, RgbImage};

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

fn io_err(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Io(format!("{what}: {e}"))
}

/// A PNG's bytes from `path`.
fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| io_err(&path.display().to_string(), e))
}

/// Decodes an image (PNG) within the image crate's default memory limits.
fn decode(bytes: &[u8], what: &str) -> Result<image::DynamicImage> {
    image::load_from_memory(bytes).map_err(|e| io_err(what, e))
}

/// Reads and decodes the image at `path` (by its content, not its name); errors name it.
pub fn open_image(path: &Path) -> Result<image::DynamicImage> {
    decode(&read(path)?, &path.display().to_string())
}

/// An RGB frame [H, W, 3] with 0..255 values.
pub fn load_rgb(path: &Path) -> Result<HostTensor> {
    rgb_from_png(&read(path)?, &path.display().to_string())
}

/// [`load_rgb`] of a file's bytes; errors name `what`.
pub fn rgb_from_png(bytes: &[u8], what: &str) -> Result<HostTensor> {
    let img = decode(bytes, what)?.to_rgb8();
    let (w, h) = img.dimensions();
    let data = img.into_raw().into_iter().map(f32::from).collect();
    Ok(HostTensor::new(&[h as usize, w as usize, 3], data))
}

/// A normal PNG [H, W, 3] with 0..65535 values, in the file's channel order.
pub fn load_normal_png(path: &Path) -> Result<HostTensor> {
    normal_from_png(&read(path)?, &path.display().to_string())
}

/// [`load_normal_png`] of a file's bytes; errors name `what`.
pub fn normal_from_png(bytes: &[u8], what: &str) -> Result<HostTensor> {
    let img = decode(bytes, what)?.to_rgb16();
    let (w, h) = img.dimensions();
    let data = img.into_raw().into_iter().map(f32::from).collect();
    Ok(HostTensor::new(&[h as usize, w as usize, 3], data))
}

/// A depth map [H, W] in metres from ORFD's 16-bit PNG (value / 256; 0 stays unknown).
pub fn load_depth_png(path: &Path) -> Result<HostTensor> {
    depth_from_png(&read(path)?, &path.display().to_string())
}

/// [`load_depth_png`] of a file's bytes; errors name `what`.
pub fn depth_from_png(bytes: &[u8], what: &str) -> Result<HostTensor> {
    let img = decode(bytes, what)?;
    let image::DynamicImage::ImageLuma16(g) = img else {
        return Err(io_err(
            what,
            format!(
                "a depth map must be a 16-bit grey PNG (metres x 256), got {:?}",
                img.color()
            ),
        ));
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
    let (h, w) = out.size();
    let mut mono = vec![0; h * w];
    out.mask_into(&mut mono)?;
    let img = GrayImage::from_raw(w as u32, h as u32, mono).expect("h x w bytes");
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
    let (h, w) = out.size();
    let mut px = vec![0; h * w * 3];
    out.overlay_into(rgb, &mut px)?;
    let img = RgbImage::from_raw(w as u32, h as u32, px).expect("h x w x 3 bytes");
    save(&img, path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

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

    /// Writes `bytes` as `name` in `dir`.
    fn put(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn broken_frames_are_errors_naming_the_file() {
        let dir = crate::testing::scratch_dir("io-broken");
        let good = dir.join("good.png");
        RgbImage::from_fn(5, 4, |x, y| Rgb([x as u8, y as u8, 7]))
            .save(&good)
            .unwrap();
        let png = std::fs::read(&good).unwrap();
        let cases = [
            put(&dir, "empty.png", b""),
            put(&dir, "text.png", b"not an image at all\n"),
            put(&dir, "truncated.png", &png[..png.len() / 2]),
            put(&dir, "header-only.png", &png[..8]),
        ];
        for p in &cases {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            for e in [
                load_rgb(p).unwrap_err(),
                load_depth_png(p).unwrap_err(),
                load_normal_png(p).unwrap_err(),
            ] {
                assert!(matches!(e, Error::Io(_)), "{name}: {e:?}");
                assert!(e.to_string().contains(&name), "{name}: {e}");
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn grey_rgba_and_16_bit_frames_become_8_bit_rgb() {
        let dir = crate::testing::scratch_dir("io-kinds");
        let grey = dir.join("grey.png");
        GrayImage::from_fn(3, 2, |x, _| image::Luma([40 * x as u8]))
            .save(&grey)
            .unwrap();
        let t = load_rgb(&grey).unwrap();
        assert_eq!(t.shape, [2, 3, 3]);
        assert_eq!(
            &t.data[3..6],
            &[40.0, 40.0, 40.0],
            "grey copied to each channel"
        );
        let rgba = dir.join("rgba.png");
        ImageBuffer::<image::Rgba<u8>, _>::from_fn(3, 2, |_, _| image::Rgba([10, 20, 30, 0]))
            .save(&rgba)
            .unwrap();
        assert_eq!(
            &load_rgb(&rgba).unwrap().data[..3],
            &[10.0, 20.0, 30.0],
            "alpha dropped"
        );
        let deep = dir.join("rgb16.png");
        ImageBuffer::<Rgb<u16>, _>::from_fn(3, 2, |_, _| Rgb([0xFFFF, 0x8080, 0x0101]))
            .save(&deep)
            .unwrap();
        // 16-bit values scaled by 255 / 65535, that is v / 257, rounded.
        assert_eq!(&load_rgb(&deep).unwrap().data[..3], &[255.0, 128.0, 1.0]);
        // An 8-bit normal map is widened by 257 (255 -> 65535).
        let n8 = dir.join("n8.png");
        RgbImage::from_fn(3, 2, |_, _| Rgb([255, 0, 128]))
            .save(&n8)
            .unwrap();
        assert_eq!(
            &load_normal_png(&n8).unwrap().data[..3],
            &[65535.0, 0.0, 128.0 * 257.0]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn mismatched_normal_or_depth_sizes_and_bad_calibrations_name_the_file() {
        let dir = crate::testing::scratch_dir("io-frames");
        let rgb = dir.join("rgb.png");
        RgbImage::new(6, 4).save(&rgb).unwrap();
        let normal = dir.join("normal.png");
        ImageBuffer::<Rgb<u16>, _>::new(5, 4).save(&normal).unwrap();
        let e = load_frame(&rgb, &NormalFiles::Png(normal))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rgb.png") && e.contains("must match"), "{e}");
        let depth = dir.join("depth.png");
        ImageBuffer::<image::Luma<u16>, _>::new(6, 3)
            .save(&depth)
            .unwrap();
        let calib = put(&dir, "calib.txt", b"cam_K: 10 0 3 0 10 2 0 0 1\n");
        let files = |depth: &Path, calib: &Path| NormalFiles::Depth {
            depth: depth.to_path_buf(),
            calib: calib.to_path_buf(),
            version: Version::V3,
        };
        let e = load_frame(&rgb, &files(&depth, &calib))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rgb.png") && e.contains("must match"), "{e}");
        // The right size, all zero (no depth anywhere): a frame, and D2NT makes it zero normals.
        ImageBuffer::<image::Luma<u16>, _>::new(6, 4)
            .save(&depth)
            .unwrap();
        assert!(load_frame(&rgb, &files(&depth, &calib)).is_ok());
        for (name, text) in [
            ("no-line.txt", "P2: 1 2 3\n"),
            ("count.txt", "cam_K: 10 0 3 0 10 2\n"),
            ("zero.txt", "cam_K: 0 0 3 0 10 2 0 0 1\n"),
            ("negative.txt", "cam_K: 10 0 3 0 -10 2 0 0 1\n"),
            ("nan.txt", "cam_K: NaN 0 3 0 10 2 0 0 1\n"),
        ] {
            let k = put(&dir, name, text.as_bytes());
            let e = load_frame(&rgb, &files(&depth, &k))
                .unwrap_err()
                .to_string();
            assert!(e.contains(name) && e.contains("cam_K"), "{name}: {e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn outputs_onto_a_folder_or_into_a_missing_one_fail_and_leave_nothing() {
        let dir = crate::testing::scratch_dir("io-out");
        let e = write_atomic(&dir, b"x").unwrap_err().to_string();
        assert!(e.contains(&*dir.to_string_lossy()), "{e}");
        let missing = dir.join("no-such-folder").join("mask.png");
        let e = write_atomic(&missing, b"x").unwrap_err().to_string();
        assert!(e.contains("no-such-folder"), "{e}");
        // Nothing half-written is left beside either target.
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert!(left.is_empty(), "{left:?}");
        let name = dir.file_name().unwrap().to_string_lossy();
        let tmp = format!(".{name}.{}.tmp", std::process::id());
        assert!(!dir.parent().unwrap().join(tmp).exists());
        // A whole file replaces the old one at once.
        let p = dir.join("report.json");
        write_atomic(&p, b"old").unwrap();
        write_atomic(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
