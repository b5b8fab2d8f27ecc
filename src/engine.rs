//! The embeddable engine: built once for a frame size and normal source, then one call
//! per camera frame.
//!
//! ```no_run
//! use otdrive::{Engine, GpuContext, model::frame::Frame, model::weights::Weights};
//! let ctx = GpuContext::new()?;
//! let weights = Weights::load(std::path::Path::new("weights/otdrive.safetensors"))?;
//! let frame = Frame::synthetic(720, 1280, 0);
//! let mut engine = Engine::new(&ctx, &weights, &frame)?;
//! let out = engine.run(&frame)?;
//! println!("traversable share {:.3}", out.traversable_share());
//! # Ok::<(), otdrive::Error>(())
//! ```

use crate::config::Config;
use crate::error::{Error, Result};
use crate::gpu::GpuContext;
use crate::model::frame::{self, Frame, NormalSource};
use crate::model::gpu::{GpuBackend, GpuModel};
use crate::model::weights::Weights;
use crate::tensor::HostTensor;

/// The result of one frame.
#[derive(Clone, Debug)]
pub struct Output {
    /// `seg.prob` [C, H0, W0]: per-class probabilities at the frame's size; channel 1 is
    /// "traversable". The channels need not sum to 1.
    pub prob: HostTensor,
    /// Scene marginals in the config's attribute order.
    pub weather: Vec<f32>,
    pub light: Vec<f32>,
    pub road: Vec<f32>,
}

impl Output {
    /// Whether pixel `i` (row-major) is traversable: channel 1 > channel 0.
    pub fn traversable(&self, i: usize) -> bool {
        let n = self.prob.shape[1] * self.prob.shape[2];
        self.prob.data[n + i] > self.prob.data[i]
    }

    /// Share of traversable pixels.
    pub fn traversable_share(&self) -> f64 {
        let n = self.prob.shape[1] * self.prob.shape[2];
        (0..n).filter(|&i| self.traversable(i)).count() as f64 / n as f64
    }
}

/// What a plan is specialised to: rebuilding is needed when any of it changes.
#[derive(Clone, Debug, PartialEq)]
struct Template {
    shape: Vec<usize>,
    depth: Option<(crate::ops::d2nt::Intrinsics, crate::ops::d2nt::Version)>,
}

fn template(f: &Frame) -> Template {
    Template {
        shape: f.rgb.shape.clone(),
        depth: match &f.normal {
            NormalSource::Png(_) => None,
            NormalSource::Depth {
                intrinsics,
                version,
                ..
            } => Some((*intrinsics, *version)),
        },
    }
}

/// A built network on one GPU context; see the module doc.
pub struct Engine<'c> {
    ctx: &'c GpuContext,
    pub config: Config,
    pub model: GpuModel,
    template: Template,
}

impl<'c> Engine<'c> {
    /// Builds the plan for frames shaped like `frame` (size, normals or depth, and the
    /// depth's intrinsics and D2NT version). Weights are uploaded once, as f16.
    pub fn new(ctx: &'c GpuContext, weights: &Weights, frame: &Frame) -> Result<Self> {
        let config = weights
            .config
            .clone()
            .ok_or_else(|| Error::Config("weights carry no otdrive.config".into()))?;
        let mut g = GpuBackend::new(ctx, weights);
        frame::forward(&mut g, &config, frame)?;
        Ok(Engine {
            ctx,
            config,
            model: g.finish()?,
            template: template(frame),
        })
    }

    /// Whether `frame` has the size, normal source and depth intrinsics this engine
    /// was built for ([`Engine::run`] refuses any other).
    pub fn fits(&self, frame: &Frame) -> bool {
        template(frame) == self.template
    }

    /// Uploads `frame`, runs the plan (one submit) and reads the output.
    pub fn run(&mut self, frame: &Frame) -> Result<Output> {
        self.submit(frame)?;
        self.read()
    }

    /// Uploads `frame` and submits the plan without waiting.
    pub fn submit(&mut self, frame: &Frame) -> Result<()> {
        if !self.fits(frame) {
            return Err(Error::Config(format!(
                "this engine was built for {:?}; frame is {:?}: build another Engine",
                self.template,
                template(frame)
            )));
        }
        self.model.set_input("frame.rgb", &frame.rgb)?;
        match &frame.normal {
            NormalSource::Png(t) => self.model.set_input("frame.normal", t)?,
            NormalSource::Depth { depth, .. } => self.model.set_input("frame.depth", depth)?,
        }
        self.model.run(self.ctx)
    }

    /// Reads the last submitted frame's output (waits for it).
    pub fn read(&self) -> Result<Output> {
        let m = |n: &str| self.model.read_dump(self.ctx, n);
        Ok(Output {
            prob: m("seg.prob")?,
            weather: m("sag.weather")?.data,
            light: m("sag.light")?.data,
            road: m("sag.road")?.data,
        })
    }
}
