//! The C ABI tests' shared fixtures: the tiny checkpoint converted once, camera frames
//! as a driver delivers them (BGR8 with padded rows, u16 depth), and the Rust API's
//! outputs for them, which the C side must give bit for bit.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use super::scratch;
use otdrive::camera::{self, Color, Depth, DepthUnit, Normals, PixelFormat};
use otdrive::capi::*;
use otdrive::model::frame::{Frame, NormalSource};
use otdrive::ops::d2nt::{Intrinsics, Version};
use otdrive::{Engine, GpuContext, Output};

/// The checkout's root.
pub fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The tiny conformance checkpoint in the engine's format, converted once.
pub fn weights() -> &'static Path {
    static W: OnceLock<PathBuf> = OnceLock::new();
    W.get_or_init(|| {
        let out = scratch("c-api-weights").join("tiny.safetensors");
        let pth = root().join("tests/fixtures/tiny/tqt_tiny.pth");
        let src = otdrive::convert::Source::read(&pth).unwrap();
        let conv = otdrive::convert::convert(&src, None).unwrap();
        conv.weights.save(&out).unwrap();
        out
    })
}

/// A camera frame as a driver delivers it: BGR8 rows with padding, u16 depth in
/// ORFD's 1/256 m.
pub struct Raw {
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub bgr: Vec<u8>,
    pub depth: Vec<u16>,
    pub k: Intrinsics,
}

pub const PAD: usize = 5;

pub fn raw(h: usize, w: usize, seed: u64) -> Raw {
    let f = Frame::synthetic(h, w, seed);
    let NormalSource::Depth {
        depth, intrinsics, ..
    } = &f.normal
    else {
        unreachable!("synthetic frames have depth")
    };
    let stride = 3 * w + PAD;
    let mut bgr = vec![0xEE; h * stride]; // the padding must not be read
    for r in 0..h {
        for c in 0..w {
            for ch in 0..3 {
                bgr[r * stride + 3 * c + ch] = f.rgb.data[3 * (r * w + c) + 2 - ch] as u8;
            }
        }
    }
    let depth = depth
        .data
        .iter()
        .map(|&m| (m * 256.0).round().min(65535.0) as u16)
        .collect();
    Raw {
        width: w,
        height: h,
        stride,
        bgr,
        depth,
        k: *intrinsics,
    }
}

impl Raw {
    pub fn frame(&self) -> Frame {
        let color = Color {
            data: &self.bgr,
            width: self.width,
            height: self.height,
            stride: self.stride,
            format: PixelFormat::Bgr8,
        };
        let depth = Depth::U16 {
            data: &self.depth,
            stride: self.width,
            unit: DepthUnit::Orfd,
        };
        let n = Normals::Depth {
            depth,
            intrinsics: self.k,
            version: Version::V3,
        };
        camera::frame(&color, &n).unwrap()
    }

    /// Writes `name.bgr` and `name.u16` into `dir`.
    pub fn write(&self, dir: &Path, name: &str) {
        std::fs::write(dir.join(format!("{name}.bgr")), &self.bgr).unwrap();
        let bytes: Vec<u8> = self.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        std::fs::write(dir.join(format!("{name}.u16")), bytes).unwrap();
    }

    pub fn options(&self) -> OtdriveOptions {
        OtdriveOptions {
            width: self.width as u32,
            height: self.height as u32,
            normals: OtdriveNormals::Depth as u32,
            fx: self.k.fx,
            fy: self.k.fy,
            cx: self.k.u0,
            cy: self.k.v0,
            d2nt: OtdriveD2nt::V3 as u32,
            adapter: std::ptr::null(),
        }
    }

    pub fn c_frame(&self) -> OtdriveFrame {
        OtdriveFrame {
            width: self.width as u32,
            height: self.height as u32,
            color: self.bgr.as_ptr(),
            color_stride: self.stride,
            color_format: OtdrivePixelFormat::Bgr8 as u32,
            depth: self.depth.as_ptr().cast(),
            depth_stride: self.width,
            depth_format: OtdriveDepthFormat::U16Orfd as u32,
            normals: std::ptr::null(),
            normals_stride: 0,
        }
    }
}

/// The Rust API's outputs for `frames`, one engine.
pub fn rust_outputs(frames: &[Raw]) -> Vec<(Output, Frame)> {
    let ctx = std::sync::Arc::new(GpuContext::new().unwrap());
    let w = otdrive::model::weights::Weights::load(weights()).unwrap();
    let first = frames[0].frame();
    let mut e = Engine::new(&ctx, &w, &first).unwrap();
    frames
        .iter()
        .map(|r| {
            let f = r.frame();
            (e.run(&f).unwrap(), f)
        })
        .collect()
}

pub fn mask(o: &Output) -> Vec<u8> {
    let (h, w) = o.size();
    let mut m = vec![0; h * w];
    o.mask_into(&mut m).unwrap();
    m
}
