//! The parsers that read untrusted bytes, one entry point each, shared by the fuzz
//! targets (`fuzz/`, cargo-fuzz) and the corpus replay that CI runs
//! (`tests/fuzz_corpus.rs`). Each returns whether the input was accepted; none may
//! panic, hang or allocate without bound on any input.

use crate::io;
use crate::model::weights::Weights;
use crate::ops::d2nt::Intrinsics;

/// A `.pth` checkpoint (zip archive, pickle, storages).
pub fn pth(data: &[u8]) -> bool {
    crate::convert::pth::read(data, "fuzz input").is_ok()
}

/// An engine weight file (safetensors, `otdrive.*` metadata, config, tensors, check).
pub fn weights(data: &[u8]) -> bool {
    Weights::from_bytes(data, "fuzz input").is_ok()
}

/// A calibration text (`cam_K:`).
pub fn calib(data: &[u8]) -> bool {
    std::str::from_utf8(data).is_ok_and(|t| Intrinsics::from_calib(t).is_ok())
}

/// A PNG as a frame, a depth map and a normal map.
pub fn png(data: &[u8]) -> bool {
    let rgb = io::rgb_from_png(data, "fuzz input").is_ok();
    let depth = io::depth_from_png(data, "fuzz input").is_ok();
    let normal = io::normal_from_png(data, "fuzz input").is_ok();
    rgb || depth || normal
}

/// A parser's entry point: whether it accepted the bytes.
pub type Parse = fn(&[u8]) -> bool;

/// Every target by the name of its folder under `fuzz/corpus/`.
pub const TARGETS: [(&str, Parse); 4] = [
    ("pth", pth),
    ("weights", weights),
    ("calib", calib),
    ("png", png),
];
