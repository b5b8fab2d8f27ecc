//! The scripts in tools/ and .ci/: the device check's plan, and shellcheck on each.

use std::path::Path;
use std::process::Command;

const SCRIPTS: [&str; 4] = [
    "tools/device-check.sh",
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
