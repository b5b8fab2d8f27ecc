//! `otdrive-convert`: a checkpoint trained with the authors' PyTorch code to the engine's
//! weight file (FP16 safetensors with `otdrive.format` and `otdrive.config`).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use otdrive::convert::{convert, ignore_reason, Source};
use otdrive::{Error, Result};

/// Converts a tqt checkpoint to the engine's weight file.
///
/// IN is a tqt checkpoint: .pth (torch.save's zip format) or .safetensors, in f32, f16 or
/// bf16, with the weights at the top level or under state_dict, optional `module.`
/// prefixes. It must carry the deploy-time buffers of switch_to_deploy()
/// (cached_prototypes, cached_{weather,light,road}_embs).
#[derive(Parser)]
#[command(name = "otdrive-convert", version)]
struct Args {
    /// The checkpoint
    #[arg(value_name = "IN")]
    input: PathBuf,
    /// The engine's weight file
    #[arg(short, long, value_name = "OUT.safetensors")]
    out: Option<PathBuf>,
    /// eva02_b16_512 or tiny [default: inferred from the shapes]
    #[arg(long, value_name = "NAME")]
    config: Option<String>,
    /// Validate only; write nothing (even with -o)
    #[arg(long)]
    check: bool,
    /// Print engine tensor, source key, shape and dtype per tensor
    #[arg(long)]
    report: bool,
}

fn main() -> ExitCode {
    match run(&Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(a: &Args) -> Result<()> {
    let input = &a.input;
    if a.out.is_none() && !a.check {
        return Err(Error::Config("give -o OUT.safetensors, or --check".into()));
    }
    let src = Source::read(input)?;
    let conv = convert(&src, a.config.as_deref())?;
    let c = conv
        .weights
        .config
        .as_ref()
        .expect("converted weights carry a config");
    if a.report {
        println!(
            "{:<72} {:<72} {:<18} dtype",
            "engine tensor", "source key", "shape"
        );
        for r in &conv.rows {
            println!(
                "{:<72} {:<72} {:<18} {}",
                r.engine,
                r.source,
                format!("{:?}", r.shape),
                r.dtype
            );
        }
    }
    for k in &conv.ignored {
        eprintln!("ignored: {k} ({})", ignore_reason(k));
    }
    eprintln!(
        "{}: {} tensors for config `{}`, {} source keys ignored",
        input.display(),
        conv.rows.len(),
        c.name,
        conv.ignored.len()
    );
    if let (Some(p), false) = (&a.out, a.check) {
        conv.weights.save(p)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
