//! Argument handling shared by the binaries: `--name value` options and `--flag`
//! switches, every unknown or repeated one an error that names it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::config::Config;
use crate::error::{Error, Result};
use crate::model::network;
use crate::model::weights::Weights;

/// Parsed `--name [value]` arguments.
pub struct Args {
    values: BTreeMap<String, Option<String>>,
}

impl Args {
    /// Parses `args`: each of `options` takes a value, each of `switches` none.
    pub fn parse(args: &[String], options: &[&str], switches: &[&str]) -> Result<Self> {
        let mut values = BTreeMap::new();
        let mut it = args.iter();
        while let Some(a) = it.next() {
            let name = a
                .strip_prefix("--")
                .ok_or_else(|| Error::Config(format!("unexpected argument `{a}`")))?;
            let v = if options.contains(&name) {
                Some(
                    it.next()
                        .ok_or_else(|| Error::Config(format!("`--{name}` needs a value")))?
                        .clone(),
                )
            } else if switches.contains(&name) {
                None
            } else {
                return Err(Error::Config(format!("unknown option `--{name}`")));
            };
            if values.insert(name.to_string(), v).is_some() {
                return Err(Error::Config(format!("`--{name}` given twice")));
            }
        }
        Ok(Args { values })
    }

    pub fn has(&self, name: &str) -> bool {
        self.values.contains_key(name)
    }

    pub fn value(&self, name: &str) -> Option<&str> {
        self.values.get(name).and_then(|v| v.as_deref())
    }

    pub fn path(&self, name: &str) -> Option<PathBuf> {
        self.value(name).map(PathBuf::from)
    }

    /// The value of `name` parsed as `T`, or `default`.
    pub fn parsed<T: std::str::FromStr>(&self, name: &str, default: T) -> Result<T> {
        match self.value(name) {
            None => Ok(default),
            Some(v) => v
                .parse()
                .map_err(|_| Error::Config(format!("`--{name} {v}`: not a valid value"))),
        }
    }
}

/// Where the weights come from: `--weights FILE`, or synthetic ones for `--config NAME`
/// (default `default_config`) drawn from `--seed N`.
pub fn weights(args: &Args, default_config: &str) -> Result<(Weights, String)> {
    if let Some(path) = args.path("weights") {
        if args.has("synthetic") {
            return Err(Error::Config(
                "give either --weights or --synthetic, not both".into(),
            ));
        }
        let w = Weights::load(Path::new(&path))?;
        return Ok((w, path.display().to_string()));
    }
    let c = Config::preset(args.value("config").unwrap_or(default_config))?;
    let seed = args.parsed("seed", 0u64)?;
    let w = Weights::synthetic(&c, &network::specs(&c), seed);
    Ok((w, format!("synthetic {} (seed {seed})", c.name)))
}
