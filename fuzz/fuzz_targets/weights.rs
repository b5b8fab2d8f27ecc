//! The weight-file reader (safetensors header, `otdrive.*` metadata, the config, the
//! tensors and their check against the network) on arbitrary bytes.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = otdrive::fuzzing::weights(data);
});
