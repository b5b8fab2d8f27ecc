//! `otdrive-convert`: a checkpoint trained with the authors' PyTorch code to the engine's
//! weight file (FP16 safetensors with `otdrive.format` and `otdrive.config`).

use std::path::PathBuf;
use std::process::ExitCode;

use otdrive::cli::Args;
use otdrive::convert::{convert, ignore_reason, Source};
use otdrive::{Error, Result};

const USAGE: &str = "usage: otdrive-convert IN -o OUT.safetensors [options]

IN is a tqt checkpoint: .pth (torch.save's zip format) or .safetensors, in f32, f16 or
bf16, with the weights at the top level or under state_dict, optional `module.` prefixes. It must carry the deploy-time
buffers of switch_to_deploy() (cached_prototypes, cached_{weather,light,road}_embs).

options:
  -o, --out OUT.safetensors   the engine's weight file
  --config NAME               eva02_b16_512 or tiny (default: inferred from the shapes)
  --check                     validate only; write nothing
  --report                    print engine tensor, source key, shape and dtype per tensor";

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.is_empty() || args.iter().any(|a| a == "-h" || a == "--help") {
        println!("{USAGE}");
        return if args.is_empty() {
            ExitCode::from(2)
        } else {
            ExitCode::SUCCESS
        };
    }
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &[String]) -> Result<()> {
    let input = PathBuf::from(&args[0]);
    let rest: Vec<String> = args[1..]
        .iter()
        .map(|a| {
            if a == "-o" {
                "--out".to_string()
            } else {
                a.clone()
            }
        })
        .collect();
    let a = Args::parse(&rest, &["out", "config"], &["check", "report"])?;
    let out = a.path("out");
    if out.is_none() && !a.has("check") {
        return Err(Error::Config("give -o OUT.safetensors, or --check".into()));
    }
    let src = Source::read(&input)?;
    let conv = convert(&src, a.value("config"))?;
    let c = conv
        .weights
        .config
        .as_ref()
        .expect("converted weights carry a config");
    if a.has("report") {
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
    if let (Some(p), false) = (out, a.has("check")) {
        conv.weights.save(&p)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}
