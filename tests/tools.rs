//! The scripts in tools/ and .ci/: the device check's plan, and shellcheck on each.

use std::path::Path;
use std::process::Command;

const SCRIPTS: [&str; 5] = [
    "tools/device-check.sh",
    "tools/install.sh",
    "tools/mesa26.sh",
    "tools/seeds.sh",
    ".ci/run",
];

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn device_check_dry_run_prints_every_step_and_touches_nothing() {
    let staged_before = root().join(".device").exists();
    let out = Command::new("bash")
        .arg(root().join("tools/device-check.sh"))
        .arg("--dry-run")
        .output()
        .expect("running bash");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plan = String::from_utf8_lossy(&out.stdout);
    for needle in [
        "VK_DRIVER_FILES",
        "otdrive info",
        "OTDRIVE_COOP=on",
        "ops::matmul ops::conv2d ops::conv_transpose ops::attention",
        "kernels",
        "otdrive-bench --frames 20",
        "bench_torch.py",
    ] {
        assert!(
            plan.contains(needle),
            "`{needle}` missing from the plan:\n{plan}"
        );
    }
    assert_eq!(
        root().join(".device").exists(),
        staged_before,
        "--dry-run must not stage anything"
    );
    let bad = Command::new("bash")
        .arg(root().join("tools/device-check.sh"))
        .arg("--frobnicate")
        .output()
        .unwrap();
    assert_eq!(
        bad.status.code(),
        Some(2),
        "an unknown option is a usage error"
    );
}

#[test]
fn scripts_are_shellcheck_clean() {
    // .ci/run installs shellcheck; by hand, without it, the test says so and passes on
    // the syntax check alone.
    for s in SCRIPTS {
        let syntax = Command::new("bash")
            .arg("-n")
            .arg(root().join(s))
            .output()
            .unwrap();
        assert!(
            syntax.status.success(),
            "{s}: {}",
            String::from_utf8_lossy(&syntax.stderr)
        );
    }
    match Command::new("shellcheck")
        .args(SCRIPTS)
        .current_dir(root())
        .output()
    {
        Ok(out) => assert!(
            out.status.success(),
            "shellcheck:\n{}",
            String::from_utf8_lossy(&out.stdout)
        ),
        Err(e) => eprintln!("shellcheck not installed ({e}): syntax checked with bash -n only"),
    }
}

/// Runs `cmd`, asserting it exits with `code`; returns its stdout and stderr.
fn run(cmd: &mut Command, code: i32) -> String {
    let out = cmd.output().expect("running a command");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.status.code(), Some(code), "{cmd:?}:\n{text}");
    text
}

#[test]
fn install_lays_out_the_library_headers_and_pkg_config_and_programs_link_both_ways() {
    // The library `cargo test` built beside this binary; installing skips the build.
    let built = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf();
    let prefix = std::env::temp_dir().join(format!("otdrive-install-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&prefix);
    let text = run(
        Command::new("bash")
            .arg(root().join("tools/install.sh"))
            .arg(&prefix)
            .env("OTDRIVE_LIB_DIR", &built),
        0,
    );
    let version = env!("CARGO_PKG_VERSION");
    assert!(
        text.contains(&format!("installed otdrive {version}")),
        "{text}"
    );
    for f in [
        format!("lib/libotdrive.so.{version}"),
        "lib/libotdrive.so.0".into(),
        "lib/libotdrive.so".into(),
        "lib/libotdrive.a".into(),
        "include/otdrive.h".into(),
        "include/otdrive.hpp".into(),
        "lib/pkgconfig/otdrive.pc".into(),
    ] {
        assert!(prefix.join(&f).exists(), "{f} not installed");
    }
    let soname = run(
        Command::new("readelf")
            .arg("-d")
            .arg(prefix.join("lib/libotdrive.so")),
        0,
    );
    assert!(soname.contains("[libotdrive.so.0]"), "{soname}");
    let flags = run(
        Command::new("pkg-config")
            .args(["--cflags", "--libs", "otdrive"])
            .env("PKG_CONFIG_PATH", prefix.join("lib/pkgconfig")),
        0,
    );
    assert!(flags.contains("-lotdrive"), "{flags}");
    // Shared, through pkg-config's flags, and static, through the archive; either
    // program loads and prints its usage (exit 2) when given no arguments.
    let example = root().join("examples/c/segment.c");
    let shared = prefix.join("segment-shared");
    let mut cc = Command::new("gcc");
    cc.arg(&example)
        .args(flags.split_whitespace())
        .arg("-o")
        .arg(&shared);
    run(&mut cc, 0);
    let usage = run(
        Command::new(&shared).env("LD_LIBRARY_PATH", prefix.join("lib")),
        2,
    );
    assert!(usage.contains("usage:"), "{usage}");
    let fixed = prefix.join("segment-static");
    let mut cc = Command::new("gcc");
    cc.arg(&example)
        .arg(format!("-I{}", prefix.join("include").display()))
        .arg(prefix.join("lib/libotdrive.a"))
        .args(["-lpthread", "-ldl", "-lm", "-o"])
        .arg(&fixed);
    run(&mut cc, 0);
    assert!(run(&mut Command::new(&fixed), 2).contains("usage:"));
    std::fs::remove_dir_all(&prefix).unwrap();
}
