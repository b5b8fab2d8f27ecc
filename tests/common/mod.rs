//! Helpers the tests of the binaries share.
#![allow(dead_code)] // each test file uses its own part of them

pub mod c_frames;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the `otdrive` binary with `args`.
pub fn otdrive(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .args(args)
        .output()
        .expect("running otdrive")
}

/// A fresh directory under the system's temp dir for one test's files.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("otdrive-cli-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Asserts that `text` contains every one of `needles`.
pub fn assert_contains_all(text: &str, needles: &[&str]) {
    for needle in needles {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
}

/// Frame `i` of a folder as ORFD names its files: `rgb/STAMP.png` (48x36), `depth/STAMP.png`
/// (uint16 metres x 256, a ground plane) and `calib/STAMP.txt`, in `[rgb, depth, calib]`.
pub fn frame_files(dirs: &[&Path; 3], stamp: &str, i: usize) {
    let (w, h) = (48u32, 36u32);
    image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 5) as u8, (y * 7) as u8, 60 * i as u8])
    })
    .save(dirs[0].join(format!("{stamp}.png")))
    .unwrap();
    image::ImageBuffer::<image::Luma<u16>, _>::from_fn(w, h, |_, y| {
        image::Luma([(256 * (60 - y)) as u16])
    })
    .save(dirs[1].join(format!("{stamp}.png")))
    .unwrap();
    std::fs::write(
        dirs[2].join(format!("{stamp}.txt")),
        "cam_K: 40 0 24 0 40 18 0 0 1\n",
    )
    .unwrap();
}
