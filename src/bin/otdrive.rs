//! The otdrive command line. `otdrive info` describes the GPU the engine would use.

use std::process::ExitCode;

use otdrive::GpuContext;

const USAGE: &str = "usage: otdrive <command>

commands:
  info    print the adapter, driver, backend, features and limits otdrive uses

environment:
  WGPU_BACKEND      restrict the backends (vulkan, metal, dx12)
  OTDRIVE_ADAPTER   pick the adapter whose name contains this text";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("info") => match GpuContext::new() {
            Ok(ctx) => {
                print!("{}", ctx.describe());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("error: {e}");
                ExitCode::FAILURE
            }
        },
        Some("-h") | Some("--help") | Some("help") => {
            println!("{USAGE}");
            ExitCode::SUCCESS
        }
        Some(other) => {
            eprintln!("error: unknown command `{other}`\n\n{USAGE}");
            ExitCode::from(2)
        }
        None => {
            eprintln!("{USAGE}");
            ExitCode::from(2)
        }
    }
}
