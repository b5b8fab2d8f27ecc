//! The PNG front-end (frame, depth and normal decoders) on arbitrary bytes.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = otdrive::fuzzing::png(data);
});
