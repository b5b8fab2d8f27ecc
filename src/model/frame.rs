//! A camera frame in, the traversability map out: upload, GPU preprocessing (and D2NT when
//! the normals come from depth), then the network (DESIGN §1 steps 1 and 9).

use super::backend::Backend;
use super::network;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::ops::d2nt::{Intrinsics, Version};
use crate::ops::preprocess::NormalLayout;
use crate::rng::Rng;
use crate::tensor::{DType, HostTensor};

/// Where the normal branch's input comes from.
#[derive(Clone, Debug)]
pub enum NormalSource {
    /// A 16-bit normal PNG as decoded: [H0, W0, 3], values 0..65535 (ORFD's precomputed
    /// normals).
    Png(HostTensor),
    /// A depth map [H0, W0] in metres (ORFD: uint16 / 256), 0 = unknown, turned into
    /// normals by D2NT on the GPU.
    Depth {
        depth: HostTensor,
        intrinsics: Intrinsics,
        version: Version,
    },
}

/// One frame: RGB [H0, W0, 3] with 0..255 values, and its normals' source.
#[derive(Clone, Debug)]
pub struct Frame {
    pub rgb: HostTensor,
    pub normal: NormalSource,
}

impl Frame {
    /// Checks the shapes; returns the frame size (H0, W0).
    pub fn size(&self) -> Result<(usize, usize)> {
        let s = &self.rgb.shape;
        let bad = |d: String| Err(Error::Config(format!("frame: {d}")));
        if s.len() != 3 || s[2] != 3 || s[0] == 0 || s[1] == 0 {
            return bad(format!("rgb {s:?} must be [H, W, 3]"));
        }
        let n = match &self.normal {
            NormalSource::Png(t) => t.shape.clone(),
            NormalSource::Depth { depth, .. } => {
                let mut v = depth.shape.clone();
                v.push(3);
                v
            }
        };
        if n != *s {
            return bad(format!(
                "normals/depth {n:?} must match the rgb frame {s:?}"
            ));
        }
        Ok((s[0], s[1]))
    }

    /// A synthetic frame of `h` x `w`: smooth colours and the depth of a ground plane
    /// seen from a car (ORFD-like intrinsics), for benchmarks and demos.
    pub fn synthetic(h: usize, w: usize, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let (a, b) = (rng.uniform() * 6.0, rng.uniform() * 6.0);
        let mut rgb = Vec::with_capacity(h * w * 3);
        for r in 0..h {
            for c in 0..w {
                let (y, x) = (r as f32 / h as f32, c as f32 / w as f32);
                for ch in 0..3 {
                    let v = 0.5 + 0.4 * (a * x + b * y + ch as f32 * 2.1).sin();
                    rgb.push((v * 255.0 + rng.uniform() * 8.0).floor().clamp(0.0, 255.0));
                }
            }
        }
        let f = w as f32 * 0.8;
        let k = Intrinsics {
            fx: f,
            fy: f,
            u0: w as f32 / 2.0,
            v0: h as f32 / 2.0,
        };
        // Ground plane 1.5 m below the camera (y down); above the horizon, sky: unknown.
        let depth = (0..h * w)
            .map(|i| {
                let v = ((i / w) as f32 + 1.0 - k.v0) / k.fy;
                if v > 0.02 {
                    (1.5 / v).min(80.0)
                } else {
                    0.0
                }
            })
            .collect();
        Frame {
            rgb: HostTensor::new(&[h, w, 3], rgb),
            normal: NormalSource::Depth {
                depth: HostTensor::new(&[h, w], depth),
                intrinsics: k,
                version: Version::V3,
            },
        }
    }
}

/// Records a whole frame: the inputs `frame.rgb` and `frame.normal` or `frame.depth`,
/// preprocessing, D2NT when needed, and the network. Returns `seg.prob` [C, H0, W0].
pub fn forward<B: Backend>(be: &mut B, c: &Config, frame: &Frame) -> Result<B::T> {
    let size = frame.size()?;
    let s = c.image_size;
    // 0..255 integers are exact in f16; 16-bit values and depths need f32.
    be.stage("preprocess");
    let x = be.input("frame.rgb", &frame.rgb, DType::F16)?;
    let rgb = be.preprocess_rgb(&x, s, c.rgb_mean, c.rgb_std)?;
    let normal = match &frame.normal {
        NormalSource::Png(t) => {
            let n = be.input("frame.normal", t, DType::F32)?;
            be.preprocess_normal(&n, s, NormalLayout::Png)?
        }
        NormalSource::Depth {
            depth,
            intrinsics,
            version,
        } => {
            let d = be.input("frame.depth", depth, DType::F32)?;
            be.stage("d2nt");
            let m = be.d2nt(&d, intrinsics, *version)?;
            be.stage("preprocess");
            be.preprocess_normal(&m, s, NormalLayout::Encoded)?
        }
    };
    network::forward(be, c, &rgb, &normal, size)
}
