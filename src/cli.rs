//! Argument types the binaries share (clap derive), and their progress bar.

use std::path::PathBuf;

use crate::config::Config;
use crate::error::Result;
use crate::model::network;
use crate::model::weights::Weights;

/// Where the weights come from.
#[derive(clap::Args, Debug)]
pub struct WeightArgs {
    /// The engine's weight file (see otdrive-convert)
    #[arg(long, value_name = "W.safetensors")]
    pub weights: Option<PathBuf>,
    /// Config of synthetic weights: eva02_b16_512 or tiny
    #[arg(
        long,
        value_name = "NAME",
        default_value = "eva02_b16_512",
        conflicts_with = "weights"
    )]
    pub config: String,
    /// Seed of synthetic weights
    #[arg(
        long,
        value_name = "N",
        default_value_t = 0,
        conflicts_with = "weights"
    )]
    pub seed: u64,
}

impl WeightArgs {
    /// The weight file, or deterministic synthetic weights for `--config` and `--seed`;
    /// with a description for reports.
    pub fn load(&self) -> Result<(Weights, String)> {
        if let Some(path) = &self.weights {
            return Ok((Weights::load(path)?, path.display().to_string()));
        }
        let c = Config::preset(&self.config)?;
        let w = Weights::synthetic(&c, &network::specs(&c), self.seed);
        Ok((w, format!("synthetic {} (seed {})", c.name, self.seed)))
    }
}

/// A progress bar on stderr for `n` frames, with frames per second and the time left
/// (drawn only where stderr is a terminal).
pub fn progress(n: usize) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} frames, {per_sec}, {eta} left",
        )
        .expect("a valid template"),
    );
    bar
}
