//! The C ABI (issue 13) called directly from Rust: every function's error paths (a status
//! and the thread's message), the version, and engines on two threads.

mod common;

use std::ffi::{CStr, CString};

use common::c_frames::{mask, raw, rust_outputs, weights};
use otdrive::capi::*;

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
