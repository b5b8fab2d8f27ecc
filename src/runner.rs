//! One frame at a time on the executor the user picked: the GPU plan ([`Engine`], rebuilt
//! when a frame's size or depth intrinsics change) or the f32 CPU reference.
//!
//! `--backend auto` (the binaries' default) takes the GPU where wgpu finds an adapter
//! that otdrive can run on, else the CPU reference, and says so on stderr.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::engine::{Engine, Output};
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::model::cpu::CpuBackend;
use crate::model::frame::{self, Frame};
use crate::model::weights::Weights;
use crate::tensor::HostTensor;

/// Which executor runs the frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Executor {
    /// The GPU where one is found, else the CPU reference.
    Auto,
    /// The GPU plan; no adapter is an error.
    Gpu,
    /// The f32 CPU reference.
    Cpu,
}

/// The GPU context `choice` asks for: `None` for the CPU reference. Under
/// [`Executor::Auto`], an adapter that is missing or lacks a required feature means the
/// CPU reference, with `note` told why.
pub fn open(choice: Executor, note: &mut dyn FnMut(String)) -> Result<Option<Arc<GpuContext>>> {
    match choice {
        Executor::Cpu => Ok(None),
        Executor::Gpu => GpuContext::new().map(|c| Some(Arc::new(c))),
        Executor::Auto => match GpuContext::new() {
            Ok(ctx) => Ok(Some(Arc::new(ctx))),
            Err(e @ (Error::NoAdapter(_) | Error::MissingFeature { .. })) => {
                note(format!(
                    "{e}; --backend auto runs the CPU reference instead (slow; --backend gpu to insist)"
                ));
                Ok(None)
            }
            Err(e) => Err(e),
        },
    }
}

/// Every dumped tensor of a frame, by dump name.
pub type Dumps = BTreeMap<String, HostTensor>;

/// Runs frames on the GPU context it was given, or on the CPU reference without one.
pub struct Runner<'a> {
    weights: &'a Weights,
    ctx: Option<&'a Arc<GpuContext>>,
    engine: Option<Engine>,
    /// Plans built so far (one per frame template seen).
    pub builds: usize,
}

impl<'a> Runner<'a> {
    pub fn new(weights: &'a Weights, ctx: Option<&'a Arc<GpuContext>>) -> Self {
        Runner {
            weights,
            ctx,
            engine: None,
            builds: 0,
        }
    }

    /// The executor, as reports name it: the adapter, or the CPU reference.
    pub fn executor(&self) -> String {
        match self.ctx {
            Some(ctx) => format!("gpu: {} ({:?})", ctx.info.name, ctx.info.backend),
            None => "cpu: the f32 reference".to_string(),
        }
    }

    /// Runs `frame`; with `dumps`, every intermediate tensor as well.
    pub fn run(&mut self, frame: &Frame, dumps: bool) -> Result<(Output, Option<Dumps>)> {
        let Some(ctx) = self.ctx else {
            let c = self
                .weights
                .config
                .as_ref()
                .ok_or_else(|| Error::Config("weights carry no otdrive.config".into()))?;
            let mut cpu = CpuBackend::new(self.weights);
            frame::forward(&mut cpu, c, frame)?;
            let d = cpu.dumps;
            let out = Output {
                prob: d["seg.prob"].clone(),
                weather: d["sag.weather"].data.clone(),
                light: d["sag.light"].data.clone(),
                road: d["sag.road"].data.clone(),
            };
            return Ok((out, dumps.then_some(d)));
        };
        // An engine of this frame's shape, and one keeping every dump if they are asked
        // for (built so the first time they are).
        if !self
            .engine
            .as_ref()
            .is_some_and(|e| e.fits(frame) && (e.has_dumps() || !dumps))
        {
            self.engine = None; // free the old plan's memory before building the next
            self.engine = Some(match dumps {
                true => Engine::with_dumps(ctx, self.weights, frame)?,
                false => Engine::new(ctx, self.weights, frame)?,
            });
            self.builds += 1;
        }
        let engine = self.engine.as_mut().expect("built just above");
        let out = engine.run(frame)?;
        let d = match dumps {
            true => Some(engine.model.read_dumps(ctx)?),
            false => None,
        };
        Ok((out, d))
    }
}
