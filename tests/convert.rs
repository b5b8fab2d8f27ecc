//! `otdrive-convert` as a user runs it.

use std::process::Command;

mod common;
use common::*;

#[test]
fn convert_errors_name_the_file_and_the_problem() {
    let d = scratch("convert");
    let convert = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_otdrive-convert"))
            .args(args)
            .output()
            .unwrap()
    };
    let cut = d.join("cut.safetensors");
    std::fs::write(&cut, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let pth = d.join("model.pth");
    std::fs::write(&pth, b"PK").unwrap();
    let cases = [
        (vec![cut.to_str().unwrap(), "--check"], "cut.safetensors"),
        (vec![pth.to_str().unwrap(), "--check"], "model.pth"),
        (vec![cut.to_str().unwrap()], "-o OUT.safetensors"),
    ];
    for (args, needle) in cases {
        let out = convert(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(needle),
            "{args:?}: {err}"
        );
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn convert_gives_one_weight_file_from_both_fixture_formats() {
    // tools/make_fixtures.py: the same tiny checkpoint as an mmcv-style .pth (float32)
    // and as .safetensors (float16).
    let d = scratch("convert-fixtures");
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny");
    let mut files = Vec::new();
    for name in ["tqt_tiny.pth", "tqt_tiny.safetensors"] {
        let out_file = d.join(format!("{name}.weights"));
        let out = Command::new(env!("CARGO_BIN_EXE_otdrive-convert"))
            .arg(fixtures.join(name))
            .args(["-o", out_file.to_str().unwrap(), "--report"])
            .output()
            .unwrap();
        assert_ok(&out);
        let (report, err) = (
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr),
        );
        for needle in [
            "ignored: text_encoder.token_embedding.weight (training-only)",
            "ignored: backbone.rope.freqs_cos (RoPE table: the engine computes its own, checked equal)",
            "for config `tiny`",
        ] {
            assert!(err.contains(needle), "{name}: `{needle}` missing from:\n{err}");
        }
        for needle in [
            "decode_head.transformer_decoder.layers.2.attentions.0.q_proj.weight",
            "decode_head.transformer_decoder.layers.2.attentions.0.attn.in_proj_weight[0/3]",
            "patch_merge1.0.weight + patch_merge1.1.*",
        ] {
            assert!(
                report.contains(needle),
                "{name}: `{needle}` missing from the report"
            );
        }
        files.push(std::fs::read(&out_file).unwrap());
    }
    std::fs::remove_dir_all(&d).unwrap();
    assert!(
        files[0] == files[1],
        "the .pth and .safetensors fixtures gave different files"
    );
}
