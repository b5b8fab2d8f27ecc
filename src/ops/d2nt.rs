//! D2NT, depth to surface normals (Feng et al., `fengyi233/depth-to-normal-translator`,
//! `d2nt/core.py` and `filters.py`): `basic` (central differences), `v2` (the
//! discontinuity-aware gradient filter) and `v3` (v2 plus the MRF refinement).
//!
//! - `depth`: [H, W] f32, the units of the focal lengths' pixels times metres (any scale:
//!   normals are scale-free). Depth <= 0 or NaN is **missing**: it counts as 0 in its
//!   neighbours' differences (as the reference sees ORFD's zeros), its own normal is the
//!   zero vector (encoded 0.5, 0.5, 0.5), and the MRF step never copies it to a neighbour.
//! - Output: [3, H, W] f32, the normal branch's input `(n + 1) / 2` with channel c holding
//!   n[2 - c] (as an (nx, ny, nz) PNG loads through OpenCV), not quantised to 16 bits.
//!
//! The math of each step is in `shaders/d2nt.wgsl`; the reference below is the same in
//! plain loops.

use crate::error::{shape_err, Error, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/d2nt.wgsl");

/// Which D2NT.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Version {
    Basic,
    V2,
    V3,
}

impl Version {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "basic" => Ok(Version::Basic),
            "v2" => Ok(Version::V2),
            "v3" => Ok(Version::V3),
            o => Err(Error::Config(format!(
                "unknown D2NT version `{o}` (basic, v2, v3)"
            ))),
        }
    }
}

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub u0: f32,
    pub v0: f32,
}

impl Intrinsics {
    /// Reads ORFD's calibration text: the line `cam_K: fx 0 u0 0 fy v0 0 0 1`; other
    /// lines are ignored.
    pub fn from_calib(text: &str) -> Result<Self> {
        let line = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("cam_K:"))
            .ok_or_else(|| Error::Config("calibration: no `cam_K:` line".into()))?;
        let v: Vec<f32> = line
            .split_whitespace()
            .map(|t| t.parse::<f32>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| Error::Config(format!("calibration: `cam_K:{line}`: {e}")))?;
        if v.len() != 9 || !v.iter().all(|x| x.is_finite()) || v[0] <= 0.0 || v[4] <= 0.0 {
            return Err(Error::Config(format!(
                "calibration: `cam_K:` needs 9 finite numbers `fx 0 u0 0 fy v0 0 0 1` with fx, fy > 0, got {v:?}"
            )));
        }
        Ok(Intrinsics {
            fx: v[0],
            fy: v[4],
            u0: v[2],
            v0: v[5],
        })
    }
}

fn source(entry: &'static str, dag: bool, encode: bool) -> ShaderSource {
    ShaderSource::new("d2nt", entry, &[SHADER])
        .bool("DAG", dag)
        .bool("ENCODE", encode)
}

/// Every variant [`d2nt`] creates, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![
        source("normals", false, true),
        source("normals", true, true),
        source("normals", true, false),
        source("mrf", false, true),
    ]
}

/// Records D2NT of `depth` [H, W] f32; see the module doc.
pub fn d2nt(pb: &mut PlanBuilder, depth: TensorId, k: &Intrinsics, v: Version) -> Result<TensorId> {
    let s = pb.shape(depth).to_vec();
    if s.len() != 2 || s.contains(&0) || pb.dtype(depth) != DType::F32 {
        return Err(shape_err(
            "d2nt",
            format!("depth {s:?} must be a non-empty f32 [H, W]"),
        ));
    }
    let params = vec![
        s[0] as u32,
        s[1] as u32,
        k.fx.to_bits(),
        k.fy.to_bits(),
        k.u0.to_bits(),
        k.v0.to_bits(),
    ];
    let groups = grid_1d(pb.ctx(), ((s[0] * s[1]) as u32).div_ceil(WG_1D));
    let label = format!("d2nt {v:?}({})", pb.short(depth));
    let normals = pb.temp(&label, &[3, s[0], s[1]], DType::F32);
    let binds = vec![
        Bind::Params(params.clone()),
        Bind::Read(depth),
        Bind::Write(normals),
    ];
    pb.dispatch(
        &label,
        source("normals", v != Version::Basic, v != Version::V3),
        binds,
        groups,
    )?;
    if v != Version::V3 {
        return Ok(normals);
    }
    let label = format!("d2nt mrf({})", pb.short(depth));
    let out = pb.temp(&label, &[3, s[0], s[1]], DType::F32);
    let binds = vec![
        Bind::Params(params),
        Bind::Read(depth),
        Bind::Write(out),
        Bind::Read(normals),
    ];
    pb.dispatch(&label, source("mrf", false, true), binds, groups)?;
    Ok(out)
}

/// The reference's view of a depth map: missing values read 0, borders REFLECT_101.
struct Depth<'a> {
    z: &'a [f32],
    h: i64,
    w: i64,
}

fn reflect101(i: i64, n: i64) -> i64 {
    if n == 1 {
        return 0;
    }
    let j = i.abs();
    if j >= n {
        2 * n - 2 - j
    } else {
        j
    }
}

fn valid(z: f32) -> bool {
    z > 0.0
}

impl Depth<'_> {
    fn at(&self, r: i64, c: i64) -> f32 {
        let z = self.z[(reflect101(r, self.h) * self.w + reflect101(c, self.w)) as usize];
        if valid(z) {
            z
        } else {
            0.0
        }
    }

    fn lap1(&self, r: i64, c: i64, dr: i64, dc: i64) -> f32 {
        let (zm, z, zp) = (
            self.at(r - dr, c - dc),
            self.at(r, c),
            self.at(r + dr, c + dc),
        );
        ((z - zm) - (zp - z)).abs()
    }

    fn lap4(&self, r: i64, c: i64) -> f32 {
        (4.0 * self.at(r, c)
            - self.at(r, c - 1)
            - self.at(r, c + 1)
            - self.at(r - 1, c)
            - self.at(r + 1, c))
        .abs()
    }

    /// The soft-min weights of `soft_min` and the thresholding of `get_DAG_filter`.
    fn dag(&self, r: i64, c: i64, dr: i64, dc: i64, i: i64, n: i64) -> (f32, f32) {
        let eps = 1e-8f32;
        let pm = if i > 0 {
            (-self.lap1(r - dr, c - dc, dr, dc)).exp()
        } else {
            0.0
        };
        let pp = if i < n - 1 {
            (-self.lap1(r + dr, c + dc, dr, dc)).exp()
        } else {
            0.0
        };
        let mut l1 = (pm + eps * 0.5) / (eps + pm + pp);
        let mut l2 = (pp + eps * 0.5) / (eps + pm + pp);
        let t = std::f32::consts::E;
        if l1 / (l2 + eps) > t {
            l1 = 1.0;
        }
        if l1 / (l2 + eps) > t {
            l2 = 0.0;
        }
        if l2 / (l1 + eps) > t {
            l1 = 0.0;
        }
        if l2 / (l1 + eps) > t {
            l2 = 1.0;
        }
        (l1, l2)
    }

    fn normal(&self, r: i64, c: i64, k: &Intrinsics, dag: bool) -> [f32; 3] {
        let z = self.at(r, c);
        let (gu, gv) = if dag {
            let (a, b) = self.dag(r, c, 0, 1, c, self.w);
            let (p, q) = self.dag(r, c, 1, 0, r, self.h);
            (
                a * (z - self.at(r, c - 1)) + b * (self.at(r, c + 1) - z),
                p * (z - self.at(r - 1, c)) + q * (self.at(r + 1, c) - z),
            )
        } else {
            (
                (self.at(r, c + 1) - self.at(r, c - 1)) / 2.0,
                (self.at(r + 1, c) - self.at(r - 1, c)) / 2.0,
            )
        };
        let (u, v) = ((c + 1) as f32 - k.u0, (r + 1) as f32 - k.v0);
        let n = [gu * k.fx, gv * k.fy, -(z + v * gv + u * gu)];
        let m = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() + 1e-8;
        [n[0] / m, n[1] / m, n[2] / m]
    }
}

/// CPU reference of [`d2nt`]: the encoded map [3, H, W].
pub fn d2nt_ref(depth: &HostTensor, k: &Intrinsics, v: Version) -> HostTensor {
    let (h, w) = (depth.shape[0], depth.shape[1]);
    let d = Depth {
        z: &depth.data,
        h: h as i64,
        w: w as i64,
    };
    let mut raw = vec![[0f32; 3]; h * w];
    for (i, n) in raw.iter_mut().enumerate() {
        if valid(depth.data[i]) {
            *n = d.normal((i / w) as i64, (i % w) as i64, k, v != Version::Basic);
        }
    }
    let picked: Vec<[f32; 3]> = if v == Version::V3 {
        (0..h * w)
            .map(|i| {
                if !valid(depth.data[i]) {
                    return [0.0; 3];
                }
                let (r, c) = ((i / w) as i64, (i % w) as i64);
                let cands = [
                    (0, -1, c > 0),
                    (0, 1, c < d.w - 1),
                    (-1, 0, r > 0),
                    (1, 0, r < d.h - 1),
                ];
                let (mut best, mut pick) = (f32::INFINITY, i);
                for (dr, dc, inside) in cands {
                    let j = ((r + dr) * d.w + c + dc) as usize;
                    if inside && valid(depth.data[j]) {
                        let l = d.lap4(r + dr, c + dc);
                        if l < best {
                            (best, pick) = (l, j);
                        }
                    }
                }
                if d.lap4(r, c) < best {
                    pick = i;
                }
                raw[pick]
            })
            .collect()
    } else {
        raw
    };
    let mut out = vec![0f32; 3 * h * w];
    for (i, n) in picked.iter().enumerate() {
        for ch in 0..3 {
            out[ch * h * w + i] = (n[2 - ch] + 1.0) * 0.5;
        }
    }
    HostTensor::new(&[3, h, w], out)
}

/// The normal (nx, ny, nz) at pixel `i` of an encoded [3, H, W] map.
pub fn decode(map: &HostTensor, i: usize) -> [f32; 3] {
    let hw = map.shape[1] * map.shape[2];
    [
        2.0 * map.data[2 * hw + i] - 1.0,
        2.0 * map.data[hw + i] - 1.0,
        2.0 * map.data[i] - 1.0,
    ]
}

#[cfg(test)]
#[path = "d2nt_tests.rs"]
mod tests;
