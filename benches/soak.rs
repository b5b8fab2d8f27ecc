//! The soak of issue 14: 10,000 tiny-config frames through one engine (`OTDRIVE_SOAK_FRAMES`
//! picks another count). Prints host RSS and the context's GPU buffers before and after,
//! and how many frames' outputs differed from their input's first run; exits non-zero
//! if any did, or if a buffer was created during the run.
//!
//! ```text
//! cargo bench --bench soak
//! ```

fn main() {
    let frames = std::env::var("OTDRIVE_SOAK_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    let s = otdrive::testing::soak(frames).unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(1)
    });
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    println!(
        "soak: {} frames in {:.1} s ({:.1} frames/s)",
        s.frames,
        s.seconds,
        s.frames as f64 / s.seconds
    );
    println!(
        "host RSS: {:.1} MiB -> {:.1} MiB",
        mib(s.rss.0),
        mib(s.rss.1)
    );
    println!(
        "GPU buffers created: {} -> {} ({:.2} MiB -> {:.2} MiB)",
        s.buffers.0,
        s.buffers.1,
        mib(s.bytes.0),
        mib(s.bytes.1)
    );
    println!(
        "frames whose output differed from the first run: {}",
        s.mismatches
    );
    if s.mismatches > 0 || s.buffers.0 != s.buffers.1 {
        std::process::exit(1);
    }
}
