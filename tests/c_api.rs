//! The C ABI (issue 13): the committed header against cbindgen's output; the C and C++
//! examples built with the system's gcc and g++, run on lavapipe on the tiny
//! conformance checkpoint, and their masks compared with the Rust API's bit for bit;
//! and every function's error paths, called directly.

mod common;

use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::{assert_ok, scratch};
use otdrive::camera::{self, Color, Depth, DepthUnit, Normals, PixelFormat};
use otdrive::capi::*;
use otdrive::model::frame::{Frame, NormalSource};
use otdrive::ops::d2nt::{Intrinsics, Version};
use otdrive::{Engine, GpuContext, Output};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The header cbindgen makes from src/capi/ (the types and the entry points; the other
/// files there declare nothing for C) with cbindgen.toml.
fn generated_header() -> String {
    let config = cbindgen::Config::from_file(root().join("cbindgen.toml")).unwrap();
    let mut out = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(root().join("src/capi/types.rs"))
        .with_src(root().join("src/capi/mod.rs"))
        .generate()
        .expect("cbindgen reads src/capi/")
        .write(&mut out);
    String::from_utf8(out).unwrap()
}

#[test]
fn the_committed_header_is_what_cbindgen_makes_now() {
    let path = root().join("include/otdrive.h");
    let want = generated_header();
    if std::env::var_os("OTDRIVE_BLESS").is_some() {
        std::fs::write(&path, &want).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        have == want,
        "include/otdrive.h is stale: regenerate it with `OTDRIVE_BLESS=1 cargo test --release --test c_api`"
    );
}

/// The tiny conformance checkpoint in the engine's format, converted once.
fn weights() -> &'static Path {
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
struct Raw {
    width: usize,
    height: usize,
    stride: usize,
    bgr: Vec<u8>,
    depth: Vec<u16>,
    k: Intrinsics,
}

const PAD: usize = 5;

fn raw(h: usize, w: usize, seed: u64) -> Raw {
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
    fn frame(&self) -> Frame {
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
    fn write(&self, dir: &Path, name: &str) {
        std::fs::write(dir.join(format!("{name}.bgr")), &self.bgr).unwrap();
        let bytes: Vec<u8> = self.depth.iter().flat_map(|d| d.to_le_bytes()).collect();
        std::fs::write(dir.join(format!("{name}.u16")), bytes).unwrap();
    }

    fn options(&self) -> OtdriveOptions {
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

    fn c_frame(&self) -> OtdriveFrame {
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
fn rust_outputs(frames: &[Raw]) -> Vec<(Output, Frame)> {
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

fn mask(o: &Output) -> Vec<u8> {
    let (h, w) = o.size();
    let mut m = vec![0; h * w];
    o.mask_into(&mut m).unwrap();
    m
}

/// The payload of a binary PGM (P5) or PPM (P6) file written as the examples do.
fn netpbm(path: &Path, magic: &str, w: usize, h: usize) -> Vec<u8> {
    let bytes = std::fs::read(path).unwrap();
    let head = format!("{magic}\n{w} {h}\n255\n");
    assert!(bytes.starts_with(head.as_bytes()), "{}", path.display());
    bytes[head.len()..].to_vec()
}

/// The folder this test binary is in, where `cargo test` also builds the library's
/// cdylib (`target/<profile>/deps/libotdrive.so`, the one of this very source).
fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().to_path_buf()
}

/// The shared library laid out as an install lays it out, in a folder of its own:
/// `libotdrive.so.0` (its soname) and the `libotdrive.so` link programs are built with.
fn lib_dir() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let built = target_dir().join("libotdrive.so");
        assert!(
            built.exists(),
            "{} is missing: the [lib] crate-type lost cdylib?",
            built.display()
        );
        let d = scratch("c-api-lib");
        std::fs::copy(&built, d.join("libotdrive.so.0")).unwrap();
        let link = d.join("libotdrive.so");
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink("libotdrive.so.0", &link).unwrap();
        d
    })
}

/// Builds `src` with `compiler` against the shared library, into `out`.
fn build_example(compiler: &str, std: &str, src: &str, out: &Path) {
    let lib = lib_dir();
    let status = Command::new(compiler)
        .arg(format!("-std={std}"))
        .args(["-Wall", "-Wextra", "-Werror", "-O1"])
        .arg("-I")
        .arg(root().join("include"))
        .arg(root().join(src))
        .arg("-L")
        .arg(lib)
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-lotdrive")
        .arg("-o")
        .arg(out)
        .status()
        .unwrap_or_else(|e| panic!("{compiler}: {e}"));
    assert!(status.success(), "{compiler} {src} failed");
}

#[test]
fn the_c_example_writes_the_mask_the_rust_api_gives() {
    let dir = scratch("c-api-c-example");
    let r = raw(60, 96, 1);
    r.write(&dir, "frame");
    let exe = dir.join("segment");
    build_example("gcc", "c11", "examples/c/segment.c", &exe);
    let out = Command::new(&exe)
        .arg(weights())
        .args([r.width, r.height].map(|v| v.to_string()))
        .args([r.k.fx, r.k.fy, r.k.u0, r.k.v0].map(|v| format!("{v:.9}")))
        .arg(dir.join("frame.bgr"))
        .arg(r.stride.to_string())
        .arg(dir.join("frame.u16"))
        .arg(dir.join("mask.pgm"))
        .output()
        .unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains(&format!("otdrive {}", env!("CARGO_PKG_VERSION"))),
        "{text}"
    );
    let want = rust_outputs(&[r]);
    let got = netpbm(&dir.join("mask.pgm"), "P5", 96, 60);
    assert_eq!(
        got,
        mask(&want[0].0),
        "the C example's mask differs from the Rust API's"
    );
}

#[test]
fn the_cpp_example_keeps_two_frames_in_flight_and_matches_the_rust_api() {
    let dir = scratch("c-api-cpp-example");
    let frames: Vec<Raw> = (0..3).map(|s| raw(60, 96, 10 + s)).collect();
    for (i, r) in frames.iter().enumerate() {
        r.write(&dir, &format!("frame_{i:03}"));
    }
    let exe = dir.join("camera_loop");
    build_example("g++", "c++17", "examples/cpp/camera_loop.cpp", &exe);
    let r = &frames[0];
    let out = Command::new(&exe)
        .arg(weights())
        .arg(&dir)
        .args([r.width, r.height, r.stride].map(|v| v.to_string()))
        .args([r.k.fx, r.k.fy, r.k.u0, r.k.v0].map(|v| format!("{v:.9}")))
        .output()
        .unwrap();
    assert_ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("3 frames"), "{text}");
    for (i, (o, f)) in rust_outputs(&frames).iter().enumerate() {
        let got = netpbm(&dir.join(format!("frame_{i:03}.mask.pgm")), "P5", 96, 60);
        assert_eq!(got, mask(o), "frame {i}: mono8 mask");
        let mut overlay = vec![0; 96 * 60 * 3];
        o.overlay_into(&f.rgb, &mut overlay).unwrap();
        let got = netpbm(&dir.join(format!("frame_{i:03}.overlay.ppm")), "P6", 96, 60);
        assert_eq!(got, overlay, "frame {i}: colour overlay");
    }
    // The C++ wrapper turns a bad call into otdrive::Error with the message.
    assert!(text.contains("caught: otdrive_engine_wait"), "{text}");
}

/// The calling thread's last message.
fn last_error() -> String {
    unsafe { CStr::from_ptr(otdrive_last_error()) }
        .to_string_lossy()
        .into_owned()
}

/// Asserts `status` and that the thread's message contains `needle`.
fn expect(status: OtdriveStatus, want: OtdriveStatus, needle: &str) {
    let m = last_error();
    assert_eq!(status, want, "{m}");
    assert!(m.contains(needle), "`{m}` does not name `{needle}`");
}

#[test]
fn every_function_returns_a_status_and_a_message_on_bad_calls() {
    use OtdriveStatus::*;
    let r = raw(30, 40, 2);
    let opts = r.options();
    let path = CString::new(weights().to_str().unwrap()).unwrap();
    let null = std::ptr::null_mut::<OtdriveEngine>();
    let mut e = null;
    unsafe {
        // create: NULL arguments, a missing file, bad options.
        expect(
            otdrive_engine_create(std::ptr::null(), &opts, &mut e),
            InvalidArgument,
            "weights_path is NULL",
        );
        expect(
            otdrive_engine_create(path.as_ptr(), std::ptr::null(), &mut e),
            InvalidArgument,
            "options is NULL",
        );
        expect(
            otdrive_engine_create(path.as_ptr(), &opts, std::ptr::null_mut()),
            InvalidArgument,
            "engine is NULL",
        );
        let missing = CString::new("/nonexistent/w.safetensors").unwrap();
        expect(
            otdrive_engine_create(missing.as_ptr(), &opts, &mut e),
            Config,
            "/nonexistent/w.safetensors",
        );
        assert!(e.is_null(), "no handle on failure");
        let bad_options = [
            (OtdriveOptions { width: 0, ..opts }, "a frame of 0x30"),
            (
                OtdriveOptions {
                    fx: f32::NAN,
                    ..opts
                },
                "fx, fy > 0",
            ),
            (
                OtdriveOptions { normals: 7, ..opts },
                "options.normals is 7; it takes 0..1",
            ),
            (OtdriveOptions { d2nt: 3, ..opts }, "options.d2nt is 3"),
        ];
        for (bad, needle) in bad_options {
            expect(
                otdrive_engine_create(path.as_ptr(), &bad, &mut e),
                InvalidArgument,
                needle,
            );
        }
        let nowhere = CString::new("no adapter is called this").unwrap();
        let elsewhere = OtdriveOptions {
            adapter: nowhere.as_ptr(),
            ..opts
        };
        expect(
            otdrive_engine_create(path.as_ptr(), &elsewhere, &mut e),
            Gpu,
            "no adapter is called this",
        );

        assert_eq!(
            otdrive_engine_create(path.as_ptr(), &opts, &mut e),
            Ok,
            "{}",
            last_error()
        );
        assert_eq!(last_error(), "");
        let frame = r.c_frame();
        let n = 30 * 40;
        let mut mask = vec![0u8; n];
        // No result before the first frame.
        expect(
            otdrive_result_mask(e, mask.as_mut_ptr(), n),
            InvalidArgument,
            "no frame has finished",
        );
        // Frames: NULL, another size, NULL buffers, bad enums, strides too short or so
        // long the span overflows.
        expect(
            otdrive_engine_segment(e, std::ptr::null()),
            InvalidArgument,
            "frame is NULL",
        );
        let bad_frames = [
            (
                OtdriveFrame { width: 41, ..frame },
                "a frame of 41x30 for an engine built for 40x30",
            ),
            (
                OtdriveFrame {
                    color: std::ptr::null(),
                    ..frame
                },
                "frame.color is NULL",
            ),
            (
                OtdriveFrame {
                    depth: std::ptr::null(),
                    ..frame
                },
                "frame.depth is NULL",
            ),
            (
                OtdriveFrame {
                    color_format: 2,
                    ..frame
                },
                "frame.color_format is 2",
            ),
            (
                OtdriveFrame {
                    depth_format: 9,
                    ..frame
                },
                "frame.depth_format is 9",
            ),
            (
                OtdriveFrame {
                    color_stride: 100,
                    ..frame
                },
                "stride 100 is shorter than a row of 120",
            ),
            (
                OtdriveFrame {
                    color_stride: usize::MAX,
                    ..frame
                },
                "30 rows of stride 18446744073709551615 overflow",
            ),
        ];
        for (bad, needle) in bad_frames {
            expect(otdrive_engine_segment(e, &bad), InvalidArgument, needle);
        }

        assert_eq!(otdrive_engine_segment(e, &frame), Ok, "{}", last_error());
        // Outputs: NULL and wrong lengths.
        expect(
            otdrive_result_mask(e, std::ptr::null_mut(), n),
            InvalidArgument,
            "out is NULL",
        );
        expect(
            otdrive_result_mask(e, mask.as_mut_ptr(), n - 1),
            InvalidArgument,
            "a buffer of 1199",
        );
        let mut prob = vec![f32::NAN; n];
        expect(
            otdrive_result_probability(e, prob.as_mut_ptr(), n + 1),
            InvalidArgument,
            "needs 1200",
        );
        let mut rgb = vec![0u8; 3 * n];
        expect(
            otdrive_result_overlay(e, rgb.as_mut_ptr(), n),
            InvalidArgument,
            "needs 3600",
        );
        let mut info: OtdriveInfo = std::mem::zeroed();
        expect(
            otdrive_engine_info(e, std::ptr::null_mut()),
            InvalidArgument,
            "info is NULL",
        );
        assert_eq!(otdrive_engine_info(e, &mut info), Ok);
        assert_eq!((info.width, info.height), (40, 30));
        let (nw, nl, nr) = (
            info.weather_count as usize,
            info.light_count as usize,
            info.road_count as usize,
        );
        let (mut w, mut l, mut rd) = (vec![0f32; nw], vec![0f32; nl], vec![0f32; nr]);
        expect(
            otdrive_result_scene(
                e,
                w.as_mut_ptr(),
                nw + 1,
                l.as_mut_ptr(),
                nl,
                rd.as_mut_ptr(),
                nr,
            ),
            InvalidArgument,
            &format!("weather: a buffer of {} for {nw} marginals", nw + 1),
        );
        // The good calls give what the Rust API gives.
        assert_eq!(otdrive_result_mask(e, mask.as_mut_ptr(), n), Ok);
        assert_eq!(otdrive_result_probability(e, prob.as_mut_ptr(), n), Ok);
        assert_eq!(
            otdrive_result_scene(
                e,
                w.as_mut_ptr(),
                nw,
                l.as_mut_ptr(),
                nl,
                rd.as_mut_ptr(),
                nr
            ),
            Ok
        );
        let want = &rust_outputs(&[raw(30, 40, 2)])[0].0;
        assert_eq!(mask, self::mask(want));
        assert_eq!(prob, want.prob.data[n..]);
        assert_eq!(
            (w, l, rd),
            (want.weather.clone(), want.light.clone(), want.road.clone())
        );

        // Tickets: NULL, two in flight and a third refused, stale ones.
        let mut t1 = 0;
        let mut t2 = 0;
        let mut t3 = 0;
        expect(
            otdrive_engine_submit(e, &frame, std::ptr::null_mut()),
            InvalidArgument,
            "ticket is NULL",
        );
        assert_eq!(otdrive_engine_submit(e, &frame, &mut t1), Ok);
        assert_eq!(otdrive_engine_submit(e, &frame, &mut t2), Ok);
        expect(
            otdrive_engine_submit(e, &frame, &mut t3),
            InvalidArgument,
            "already in flight",
        );
        assert_eq!(otdrive_engine_wait(e, t2), Ok);
        assert_eq!(otdrive_engine_wait(e, t1), Ok);
        expect(
            otdrive_engine_wait(e, t1),
            InvalidArgument,
            &format!("ticket {t1} is not in flight"),
        );
        expect(
            otdrive_engine_wait(e, 12345),
            InvalidArgument,
            "ticket 12345 is not in flight",
        );

        // Handles: NULL, destroyed, made up.
        expect(
            otdrive_engine_segment(null, &frame),
            InvalidArgument,
            "the engine handle is NULL",
        );
        assert_eq!(otdrive_engine_destroy(e), Ok);
        expect(
            otdrive_engine_segment(e, &frame),
            InvalidArgument,
            "is not live",
        );
        expect(
            otdrive_result_mask(e, mask.as_mut_ptr(), n),
            InvalidArgument,
            "is not live",
        );
        expect(otdrive_engine_wait(e, t1), InvalidArgument, "is not live");
        expect(otdrive_engine_destroy(e), InvalidArgument, "is not live");
        let made_up = 0xdead_usize as *mut OtdriveEngine;
        expect(
            otdrive_engine_info(made_up, &mut info),
            InvalidArgument,
            "is not live",
        );
        assert_eq!(otdrive_engine_destroy(null), Ok, "NULL is a no-op");
    }
    let v = unsafe { CStr::from_ptr(otdrive_version()) }
        .to_str()
        .unwrap();
    assert_eq!(
        v,
        format!("{OTDRIVE_VERSION_MAJOR}.{OTDRIVE_VERSION_MINOR}.{OTDRIVE_VERSION_PATCH}")
    );
}

#[test]
fn two_engines_on_two_threads_give_what_one_engine_alone_gives() {
    let frames = [raw(30, 40, 3), raw(30, 40, 4)];
    let want = rust_outputs(&frames);
    let path = CString::new(weights().to_str().unwrap()).unwrap();
    std::thread::scope(|s| {
        let runs: Vec<_> = (0..2)
            .map(|t| {
                let (path, frames) = (&path, &frames);
                s.spawn(move || {
                    let mut e = std::ptr::null_mut();
                    let opts = frames[0].options();
                    unsafe {
                        assert_eq!(
                            otdrive_engine_create(path.as_ptr(), &opts, &mut e),
                            OtdriveStatus::Ok
                        );
                        let mut masks = Vec::new();
                        for i in 0..4 {
                            let f = frames[(i + t) % 2].c_frame();
                            assert_eq!(otdrive_engine_segment(e, &f), OtdriveStatus::Ok);
                            let mut m = vec![0u8; 1200];
                            assert_eq!(
                                otdrive_result_mask(e, m.as_mut_ptr(), 1200),
                                OtdriveStatus::Ok
                            );
                            masks.push(((i + t) % 2, m));
                        }
                        assert_eq!(otdrive_engine_destroy(e), OtdriveStatus::Ok);
                        masks
                    }
                })
            })
            .collect();
        for run in runs {
            for (i, m) in run.join().unwrap() {
                assert_eq!(m, mask(&want[i].0), "frame {i} on a second thread");
            }
        }
    });
}
