//! The `otdrive` binary as a user runs it.

use std::process::Command;

fn otdrive(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .args(args)
        .output()
        .expect("running otdrive")
}

#[test]
fn info_names_the_adapter_backend_features_and_limits() {
    let out = otdrive(&["info"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "otdrive info failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    for needle in [
        "adapter:",
        "driver:",
        "backend:",
        "SHADER_F16 yes",
        "SUBGROUP",
        "TIMESTAMP_QUERY",
        "max_storage_buffer_binding_size",
    ] {
        assert!(text.contains(needle), "`{needle}` missing from:\n{text}");
    }
}

#[test]
fn an_adapter_filter_that_matches_nothing_is_a_clear_error() {
    let out = Command::new(env!("CARGO_BIN_EXE_otdrive"))
        .arg("info")
        .env("OTDRIVE_ADAPTER", "no-such-gpu-xyz")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("OTDRIVE_ADAPTER")
            && err.contains("no-such-gpu-xyz")
            && err.contains("matches none"),
        "{err}"
    );
}

#[test]
fn an_unknown_command_prints_usage_and_exits_2() {
    let out = otdrive(&["segmnet"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unknown command `segmnet`") && err.contains("usage:"),
        "{err}"
    );
}
