//! The calibration parser (`cam_K:`) on arbitrary bytes.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = otdrive::fuzzing::calib(data);
});
