//! The C ABI (issue 13) as C and C++ programs see it: the committed header against
//! cbindgen's output, and the C and C++ examples built with the system's gcc and g++, run
//! on lavapipe on the tiny conformance checkpoint, their masks compared with the Rust
//! API's bit for bit. Every function called directly from Rust: `c_api_calls.rs`.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use common::c_frames::{mask, raw, root, rust_outputs, weights, Raw};
use common::{assert_ok, scratch};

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
