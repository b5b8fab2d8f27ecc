//! The `.pth` reader (zip archive, pickle, storages) on arbitrary bytes: an error or a
//! state dict, never a panic, a hang or an allocation past the input's size.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = otdrive::fuzzing::pth(data);
});
