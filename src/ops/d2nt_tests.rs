use super::*;
use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

const VERSIONS: [Version; 3] = [Version::Basic, Version::V2, Version::V3];

fn run_gpu(depth: &HostTensor, k: &Intrinsics, v: Version) -> HostTensor {
    let mut pb = PlanBuilder::new(gpu());
    let d = pb.input("depth", &depth.shape, DType::F32);
    let out = d2nt(&mut pb, d, k, v).unwrap();
    pb.keep(out);
    let plan = pb.finish().unwrap();
    run_plan(&plan, &[(d, depth)], out)
}

/// A depth map of a few planes with steps between them, noise, and missing values of
/// every kind (0, NaN, negative).
fn scene(h: usize, w: usize, rng: &mut Rng) -> HostTensor {
    let mut z = Vec::with_capacity(h * w);
    for r in 0..h {
        for c in 0..w {
            let base = if c < w / 3 {
                4.0 + 0.01 * r as f32
            } else if r < h / 2 {
                9.0 - 0.02 * c as f32
            } else {
                2.5
            };
            z.push(base + 0.05 * rng.uniform());
        }
    }
    for bad in [0.0, f32::NAN, -3.0].iter().cycle().take(12) {
        let j = rng.below(h * w);
        z[j] = *bad;
    }
    HostTensor::new(&[h, w], z)
}

const K: Intrinsics = Intrinsics {
    fx: 520.0,
    fy: 515.0,
    u0: 30.5,
    v0: 17.0,
};

#[test]
fn gpu_matches_reference_on_a_scene_with_steps_and_missing_depth() {
    let mut rng = Rng::new(seed());
    // Not multiples of the workgroup; and ORFD's 1280x720 for the real frame size.
    for (h, w) in [(37, 61), (720, 1280)] {
        let depth = scene(h, w, &mut rng);
        for v in VERSIONS {
            let want = d2nt_ref(&depth, &K, v);
            let got = run_gpu(&depth, &K, v);
            // f32 on both sides; exp and sqrt differ by an ulp or two.
            assert_close(&format!("d2nt {v:?} {h}x{w}"), &got, &want, 1e-5, 1e-4);
        }
    }
}

#[test]
fn missing_depth_gives_the_zero_normal() {
    let mut rng = Rng::new(seed());
    let depth = scene(20, 30, &mut rng);
    for v in VERSIONS {
        let got = run_gpu(&depth, &K, v);
        let hw = 600;
        for (i, &z) in depth.data.iter().enumerate() {
            let enc = [got.data[i], got.data[hw + i], got.data[2 * hw + i]];
            if !valid(z) {
                assert_eq!(enc, [0.5; 3], "{v:?} pixel {i} (depth {z})");
            } else {
                let n = decode(&got, i);
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                assert!((len - 1.0).abs() < 1e-3, "{v:?} pixel {i}: |n| = {len}");
            }
        }
    }
}

fn angle_deg(a: [f32; 3], b: [f32; 3]) -> f32 {
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let la = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let lb = (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt();
    (dot / (la * lb)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Ray direction of pixel (row, col), D2NT's 1-based convention, with z = 1.
fn ray(k: &Intrinsics, row: usize, col: usize) -> [f32; 3] {
    [
        ((col + 1) as f32 - k.u0) / k.fx,
        ((row + 1) as f32 - k.v0) / k.fy,
        1.0,
    ]
}

#[test]
fn planes_give_their_analytic_normal() {
    // Issue 4: angle error <= 0.5 degrees away from depth edges (here the image border).
    let k = Intrinsics {
        fx: 500.0,
        fy: 480.0,
        u0: 80.5,
        v0: 60.0,
    };
    let (h, w) = (120, 160);
    let planes = [[0.1f32, 0.8, 0.6], [-0.3, 0.2, 0.9], [0.0, 0.0, 1.0]];
    for n in planes {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let n = [n[0] / len, n[1] / len, n[2] / len];
        let d = 3.0f32; // plane n . X = d, in front of the camera
        let z: Vec<f32> = (0..h * w)
            .map(|i| {
                let r = ray(&k, i / w, i % w);
                d / (n[0] * r[0] + n[1] * r[1] + n[2] * r[2])
            })
            .collect();
        let depth = HostTensor::new(&[h, w], z);
        // D2NT's normal faces the camera: -n for d > 0.
        let want = [-n[0], -n[1], -n[2]];
        for v in VERSIONS {
            let got = run_gpu(&depth, &k, v);
            let mut worst = 0f32;
            for r in 1..h - 1 {
                for c in 1..w - 1 {
                    worst = worst.max(angle_deg(decode(&got, r * w + c), want));
                }
            }
            eprintln!("plane {n:?} {v:?}: worst angle {worst:.4} deg");
            assert!(worst <= 0.5, "plane {n:?} {v:?}: {worst} deg");
        }
    }
}

#[test]
fn a_sphere_gives_its_analytic_normals_away_from_the_silhouette() {
    let k = Intrinsics {
        fx: 300.0,
        fy: 300.0,
        u0: 64.5,
        v0: 48.5,
    };
    let (h, w) = (96, 128);
    let (centre, radius) = ([0.1f32, -0.05, 3.0], 1.0f32);
    let mut z = vec![0f32; h * w];
    let mut normal = vec![None; h * w];
    let mut analytic = vec![[0f32; 3]; h * w];
    for (i, zi) in z.iter_mut().enumerate() {
        let d = ray(&k, i / w, i % w);
        let dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        let dc = d[0] * centre[0] + d[1] * centre[1] + d[2] * centre[2];
        let cc = centre.iter().map(|v| v * v).sum::<f32>();
        let disc = dc * dc - dd * (cc - radius * radius);
        if disc > 0.0 {
            let t = (dc - disc.sqrt()) / dd;
            *zi = t; // z of the ray is 1, so the depth is t
            let x = [t * d[0], t * d[1], t * d[2]];
            let n = [
                (x[0] - centre[0]) / radius,
                (x[1] - centre[1]) / radius,
                (x[2] - centre[2]) / radius,
            ];
            // Away from the silhouette: the surface faces the camera within 60 degrees.
            let view = [-d[0] / dd.sqrt(), -d[1] / dd.sqrt(), -d[2] / dd.sqrt()];
            analytic[i] = n;
            if angle_deg(n, view) < 60.0 {
                normal[i] = Some(n);
            }
        }
    }
    // Away from depth edges: every pixel within 2 of it hits the sphere.
    let near_edge = |i: usize| {
        let (r, c) = ((i / w) as i64, (i % w) as i64);
        (-2..=2).any(|dr: i64| {
            (-2..=2).any(|dc: i64| {
                let (rr, cc) = (r + dr, c + dc);
                rr < 0
                    || cc < 0
                    || rr >= h as i64
                    || cc >= w as i64
                    || z[rr as usize * w + cc as usize] == 0.0
            })
        })
    };
    for (i, n) in normal.iter_mut().enumerate() {
        if near_edge(i) {
            *n = None;
        }
    }
    let depth = HostTensor::new(&[h, w], z);
    for v in VERSIONS {
        let got = run_gpu(&depth, &k, v);
        let (mut worst, mut count) = (0f32, 0);
        for (i, n) in normal.iter().enumerate() {
            if let Some(n) = n {
                let g = decode(&got, i);
                let err = if v == Version::V3 {
                    // The MRF step copies the normal of a 4-neighbour or keeps its own:
                    // the closest of those analytic normals.
                    [0i64, -1, 1, -(w as i64), w as i64]
                        .iter()
                        .map(|o| angle_deg(g, analytic[(i as i64 + o) as usize]))
                        .fold(f32::INFINITY, f32::min)
                } else {
                    angle_deg(g, *n)
                };
                worst = worst.max(err);
                count += 1;
            }
        }
        eprintln!("sphere {v:?}: worst angle {worst:.4} deg over {count} pixels");
        assert!(count > 2000);
        assert!(worst <= 0.5, "sphere {v:?}: {worst} deg");
    }
}

#[test]
fn orfd_calibration_is_read() {
    let text = "P2: 1 2 3\ncam_K: 1029.0 0 640.5 0 1030.5 360.25 0 0 1\nother";
    let k = Intrinsics::from_calib(text).unwrap();
    assert_eq!(
        k,
        Intrinsics {
            fx: 1029.0,
            fy: 1030.5,
            u0: 640.5,
            v0: 360.25
        }
    );
    let e = Intrinsics::from_calib("cam_K: 1 0 2")
        .unwrap_err()
        .to_string();
    assert!(e.contains("9 finite numbers"), "{e}");
    // Focal lengths that are not a number, infinite, zero or negative; a stray NaN elsewhere.
    for bad in [
        "cam_K: NaN 0 640 0 1000 360 0 0 1",
        "cam_K: 1000 0 640 0 inf 360 0 0 1",
        "cam_K: 0 0 640 0 1000 360 0 0 1",
        "cam_K: 1000 0 640 0 -5 360 0 0 1",
        "cam_K: 1000 0 nan 0 1000 360 0 0 1",
        "cam_K: 1000 0 640 0 1000 360 0 0 one",
    ] {
        let e = Intrinsics::from_calib(bad).unwrap_err().to_string();
        assert!(e.contains("cam_K"), "{bad}: {e}");
    }
    assert!(Intrinsics::from_calib("nothing")
        .unwrap_err()
        .to_string()
        .contains("cam_K"));
}
