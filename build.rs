//! Gives the C library (cdylib) a soname, so that programs linked against
//! `libotdrive.so` find `libotdrive.so.0` at run time, as `tools/install.sh` lays it out.

fn main() {
    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("linux") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libotdrive.so.0");
    }
    println!("cargo:rerun-if-changed=build.rs");
}
