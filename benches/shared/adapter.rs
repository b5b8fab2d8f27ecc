//! The benchmarks' GPU context: opened, its adapter printed first, or the error printed
//! and the run ended.

use otdrive::gpu::GpuContext;

/// A context on the default adapter, after printing `adapter: NAME (BACKEND, DRIVER)`.
pub(crate) fn open() -> GpuContext {
    let ctx = match GpuContext::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "adapter: {} ({:?}, {})",
        ctx.info.name, ctx.info.backend, ctx.info.driver_info
    );
    ctx
}
