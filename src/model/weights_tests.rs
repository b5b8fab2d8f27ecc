//! Bad weight files (issue 14): each is refused by `Weights::load` with an error that
//! names the file and what is wrong, never a panic. The files are a valid tiny-config
//! weight file taken apart and put together again with one thing broken.

use std::path::{Path, PathBuf};

use super::*;
use crate::model::network;
use crate::testing::scratch_dir;

/// A valid tiny weight file's header (JSON) and data.
fn valid(dir: &Path) -> (serde_json::Map<String, serde_json::Value>, Vec<u8>) {
    let c = Config::tiny();
    let p = dir.join("valid.safetensors");
    Weights::synthetic(&c, &network::specs(&c), 4)
        .save(&p)
        .unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header, bytes[8 + n..].to_vec())
}

/// A file of `header` then `data`, the format's way.
fn file(
    dir: &Path,
    name: &str,
    header: &serde_json::Map<String, serde_json::Value>,
    data: &[u8],
) -> PathBuf {
    let mut text = serde_json::Value::Object(header.clone()).to_string();
    while !text.len().is_multiple_of(8) {
        text.push(' ');
    }
    let mut bytes = (text.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(text.as_bytes());
    bytes.extend_from_slice(data);
    raw(dir, name, &bytes)
}

fn raw(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Loads `path`; asserts a config error naming the file and every one of `needles`.
fn refused(path: &Path, needles: &[&str]) {
    let e = match Weights::load(path) {
        Ok(_) => panic!("{} loaded", path.display()),
        Err(e) => e,
    };
    assert!(matches!(e, Error::Config(_)), "{}: {e:?}", path.display());
    let text = e.to_string();
    let name = path.file_name().unwrap().to_string_lossy();
    assert!(text.contains(&*name), "`{name}` missing from: {text}");
    for n in needles {
        assert!(text.contains(n), "`{n}` missing from: {text}");
    }
}

const A_TENSOR: &str = "cls_token";

/// The first tensor of the header (by name) that is not metadata.
fn some_tensor(h: &serde_json::Map<String, serde_json::Value>) -> String {
    h.keys()
        .find(|k| k.ends_with(A_TENSOR))
        .expect("a cls_token")
        .clone()
}

#[test]
fn broken_containers_are_refused_naming_the_file() {
    let dir = scratch_dir("weights-containers");
    let (h, data) = valid(&dir);
    refused(&raw(&dir, "empty.safetensors", b""), &[]);
    let mut rng = crate::rng::Rng::new(crate::testing::seed());
    let noise: Vec<u8> = (0..4096).map(|_| (rng.uniform() * 256.0) as u8).collect();
    refused(&raw(&dir, "noise.safetensors", &noise), &[]);
    let mut absurd = u64::MAX.to_le_bytes().to_vec();
    absurd.extend_from_slice(b"{}");
    refused(&raw(&dir, "absurd-header.safetensors", &absurd), &[]);
    let mut bad_json = 16u64.to_le_bytes().to_vec();
    bad_json.extend_from_slice(b"{\"a\": [1, 2,   ");
    refused(&raw(&dir, "bad-json.safetensors", &bad_json), &[]);
    // Truncated: the header promises more data than there is.
    let whole = file(&dir, "whole.safetensors", &h, &data);
    let bytes = std::fs::read(&whole).unwrap();
    refused(
        &raw(&dir, "truncated.safetensors", &bytes[..bytes.len() - 100]),
        &[],
    );
    // An offset past the data.
    let mut off = h.clone();
    let t = some_tensor(&h);
    off[&t]["data_offsets"] = serde_json::json!([data.len() + 8, data.len() + 16]);
    refused(&file(&dir, "offsets.safetensors", &off, &data), &[]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_or_garbled_metadata_is_refused_naming_the_key() {
    let dir = scratch_dir("weights-metadata");
    let (h, data) = valid(&dir);
    let with_meta = |name: &str, meta: serde_json::Value| {
        let mut m = h.clone();
        m.insert("__metadata__".into(), meta);
        file(&dir, name, &m, &data)
    };
    let config = h["__metadata__"][METADATA_KEY].clone();
    refused(
        &with_meta("no-meta.safetensors", serde_json::json!({})),
        &[FORMAT_KEY],
    );
    refused(
        &with_meta(
            "format-99.safetensors",
            serde_json::json!({ FORMAT_KEY: "99", METADATA_KEY: config }),
        ),
        &[FORMAT_KEY, "\"99\""],
    );
    refused(
        &with_meta(
            "no-config.safetensors",
            serde_json::json!({ FORMAT_KEY: FORMAT_VERSION }),
        ),
        &[METADATA_KEY],
    );
    refused(
        &with_meta(
            "garbled-config.safetensors",
            serde_json::json!({ FORMAT_KEY: FORMAT_VERSION, METADATA_KEY: "{\"name\": 3" }),
        ),
        &[],
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn tensors_the_network_does_not_expect_are_refused_naming_them() {
    let dir = scratch_dir("weights-tensors");
    let (h, data) = valid(&dir);
    let t = some_tensor(&h);
    // The format wants every data byte owned by a tensor, so a missing tensor is one
    // whose bytes went to another name.
    let mut missing = h.clone();
    let entry = missing.remove(&t).unwrap();
    missing.insert("renamed.cls_token".into(), entry);
    refused(
        &file(&dir, "missing.safetensors", &missing, &data),
        &[
            "missing: `",
            &t,
            "not read by the network: `renamed.cls_token`",
        ],
    );
    // An extra tensor with bytes of its own after the others.
    let mut extra = h.clone();
    extra.insert(
        "stray.weight".into(),
        serde_json::json!({ "dtype": "F32", "shape": [2], "data_offsets": [data.len(), data.len() + 8] }),
    );
    let mut more = data.clone();
    more.extend_from_slice(&[0; 8]);
    refused(
        &file(&dir, "extra.safetensors", &extra, &more),
        &["not read", "stray.weight"],
    );
    // The same bytes under another shape (same element count, so only the shape is wrong).
    let mut shape = h.clone();
    let dims: Vec<u64> = h[&t]["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let n: u64 = dims.iter().product();
    shape[&t]["shape"] = serde_json::json!([n]);
    refused(
        &file(&dir, "shape.safetensors", &shape, &data),
        &["wrong shape", &t],
    );
    // An integer dtype where a float is expected (same byte length for I16 and F16).
    let mut dtype = h.clone();
    let was = dtype[&t]["dtype"].as_str().unwrap().to_string();
    dtype[&t]["dtype"] = serde_json::json!(if was == "F16" { "I16" } else { "I32" });
    refused(
        &file(&dir, "dtype.safetensors", &dtype, &data),
        &[&t, "expected F16 or F32"],
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn non_finite_values_are_refused_on_save_and_on_load_naming_the_tensor() {
    let dir = scratch_dir("weights-finite");
    let c = Config::tiny();
    let mut w = Weights::synthetic(&c, &network::specs(&c), 5);
    let name = w
        .map
        .keys()
        .find(|k| k.ends_with(A_TENSOR))
        .unwrap()
        .clone();
    w.map.get_mut(&name).unwrap().data[3] = f32::NAN;
    let out = dir.join("nan.safetensors");
    let e = w.save(&out).unwrap_err().to_string();
    assert!(
        e.contains(&name) && e.contains("non-finite") && e.contains("nan.safetensors"),
        "{e}"
    );
    assert!(!out.exists(), "nothing written");
    // A file whose bytes hold an Inf (f16 0x7c00) where the saver would not put one.
    let (h, mut data) = valid(&dir);
    let t = some_tensor(&h);
    let start = h[&t]["data_offsets"][0].as_u64().unwrap() as usize;
    match h[&t]["dtype"].as_str().unwrap() {
        "F16" => data[start..start + 2].copy_from_slice(&0x7c00u16.to_le_bytes()),
        _ => data[start..start + 4].copy_from_slice(&f32::INFINITY.to_le_bytes()),
    }
    refused(
        &file(&dir, "inf.safetensors", &h, &data),
        &["non-finite", &t],
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
