//! The embeddable engine: built once for a frame size and normal source, then one call
//! per camera frame.
//!
//! ```no_run
//! use otdrive::{Engine, GpuContext, model::frame::Frame, model::weights::Weights};
//! let ctx = std::sync::Arc::new(GpuContext::new()?);
//! let weights = Weights::load(std::path::Path::new("weights/otdrive.safetensors"))?;
//! let frame = Frame::synthetic(720, 1280, 0);
//! let mut engine = Engine::new(&ctx, &weights, &frame)?;
//! let out = engine.run(&frame)?;
//! println!("traversable share {:.3}", out.traversable_share());
//! # Ok::<(), otdrive::Error>(())
//! ```

#![warn(missing_docs)]

use std::sync::Arc;

use crate::config::Config;
use crate::error::{Error, Result};
use crate::gpu::tensor::ReadBack;
use crate::gpu::GpuContext;
use crate::model::frame::{self, Frame, NormalSource};
use crate::model::gpu::{GpuBackend, GpuModel, GpuWeights};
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
    /// Light marginal: one probability per entry of the config's `scene.light`,
    /// summing to 1.
    pub light: Vec<f32>,
    /// Road marginal: one probability per entry of the config's `scene.road`,
    /// summing to 1.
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

    /// The frame's (height, width).
    pub fn size(&self) -> (usize, usize) {
        (self.prob.shape[1], self.prob.shape[2])
    }

    fn check_len(&self, what: &str, len: usize, per_pixel: usize) -> Result<usize> {
        let (h, w) = self.size();
        match len == h * w * per_pixel {
            true => Ok(h * w),
            false => Err(Error::Input(format!(
                "{what}: a buffer of {len} for a {w}x{h} frame, which needs {}",
                h * w * per_pixel
            ))),
        }
    }

    /// The traversable probability (channel 1), row-major [H, W], into `out`.
    pub fn probability_into(&self, out: &mut [f32]) -> Result<()> {
        let n = self.check_len("probability", out.len(), 1)?;
        out.copy_from_slice(&self.prob.data[n..2 * n]);
        Ok(())
    }

    /// The traversable decision as mono8, row-major [H, W]: 255 where channel 1 >
    /// channel 0, else 0.
    pub fn mask_into(&self, out: &mut [u8]) -> Result<()> {
        self.check_len("mask", out.len(), 1)?;
        for (i, o) in out.iter_mut().enumerate() {
            *o = if self.traversable(i) { 255 } else { 0 };
        }
        Ok(())
    }

    /// The frame's RGB [H, W, 3] (0..255, as `Frame::rgb`) with the traversable area
    /// tinted green, into `out` as packed RGB8 [H, W, 3].
    pub fn overlay_into(&self, rgb: &HostTensor, out: &mut [u8]) -> Result<()> {
        let n = self.check_len("overlay", out.len(), 3)?;
        if rgb.data.len() != 3 * n {
            return Err(Error::Input(format!(
                "overlay: an RGB frame of {:?} for a map of {:?}",
                rgb.shape,
                self.size()
            )));
        }
        for (i, (px, o)) in rgb.data.chunks(3).zip(out.chunks_mut(3)).enumerate() {
            let green = self.traversable(i);
            for c in 0..3 {
                let tint = match (green, c) {
                    (true, 1) => 255.0,
                    (true, _) => 0.0,
                    (false, _) => px[c],
                };
                o[c] = (0.55 * px[c] + 0.45 * tint).round() as u8;
            }
        }
        Ok(())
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
///
/// An engine is `Send`: build it on one thread and drive it from another. Its methods
/// take `&mut self`, so one engine serves one thread at a time; several engines (one
/// per camera) may share one [`GpuContext`] from several threads, since wgpu's device
/// and queue are thread-safe.
pub struct Engine {
    ctx: Arc<GpuContext>,
    /// The model's config, from the weight file's `otdrive.config`.
    pub config: Config,
    /// The built network: the plan recorded for this engine's frame size and normal
    /// source, with its input slots and dumped tensors.
    pub model: GpuModel,
    /// The weights' device copies, shared with the engines built with the same.
    weights: Arc<GpuWeights>,
    template: Template,
    /// The outputs' read-backs, made once ([`OUTPUTS`] in order), one per frame in
    /// flight, and the ticket each one holds.
    slots: Vec<(ReadBack, Option<u64>)>,
    next_ticket: u64,
    /// Built with every dump kept ([`Engine::with_dumps`]).
    dumps: bool,
}

/// Frames an engine keeps in flight at most: [`Engine::submit`] refuses a third until
/// one is waited for.
pub const IN_FLIGHT: usize = 2;

/// A submitted frame, redeemed once by [`Engine::wait`].
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct Ticket(u64);

impl Ticket {
    /// The ticket's number (increasing from 1 per engine), for the C ABI.
    pub fn id(&self) -> u64 {
        self.0
    }

    /// The ticket numbered `id`; [`Engine::wait`] refuses any it did not hand out.
    pub fn from_id(id: u64) -> Ticket {
        Ticket(id)
    }
}

/// The dumps a frame's [`Output`] is read from.
const OUTPUTS: [&str; 4] = ["seg.prob", "sag.weather", "sag.light", "sag.road"];

/// Bytes per frame pixel of the largest buffer that grows with the frame: D2NT's normals,
/// f32 [H, W, 3] (measured on recorded plans by
/// `tests::frame_sized_buffers_stay_within_the_bytes_per_pixel_bound`).
pub const FRAME_BYTES_PER_PIXEL: u64 = 12;

/// Refuses a frame of `h` x `w` whose largest buffer would exceed `limit` bytes (the
/// adapter's [`GpuContext::max_binding_bytes`]), saying the largest frame it takes.
pub fn check_frame_size(h: usize, w: usize, limit: u64, adapter: &str) -> Result<()> {
    let need = FRAME_BYTES_PER_PIXEL * (h as u64) * (w as u64);
    if need <= limit {
        return Ok(());
    }
    let max_pixels = limit / FRAME_BYTES_PER_PIXEL;
    let scale = (max_pixels as f64 / (h as f64 * w as f64)).sqrt();
    Err(Error::FrameTooLarge {
        width: w,
        height: h,
        need,
        limit,
        adapter: adapter.to_string(),
        max_pixels,
        max_width: (w as f64 * scale) as usize,
        max_height: (h as f64 * scale) as usize,
    })
}

impl Engine {
    /// Builds the plan for frames shaped like `frame` (size, normals or depth, and the
    /// depth's intrinsics and D2NT version). Weights are uploaded once, as f16. A frame
    /// larger than the adapter's buffers take is refused first ([`Error::FrameTooLarge`]),
    /// before any GPU call.
    pub fn new(ctx: &Arc<GpuContext>, weights: &Weights, frame: &Frame) -> Result<Self> {
        Self::with_weights(ctx, weights, &GpuWeights::new(), frame)
    }

    /// [`Engine::new`] taking the weights' device copies from `shared`, which engines of
    /// the same weight file on the same context (one per camera) pass alike so that the
    /// device holds one copy.
    pub fn with_weights(
        ctx: &Arc<GpuContext>,
        weights: &Weights,
        shared: &Arc<GpuWeights>,
        frame: &Frame,
    ) -> Result<Self> {
        Self::build(ctx, weights, shared, frame, false)
    }

    /// [`Engine::new`] keeping every intermediate the model dumps, for
    /// `engine.model.read_dumps` after a frame (`otdrive --dump`, comparisons with the
    /// authors' forward pass). An engine without them keeps only its outputs: the
    /// others' memory is reused and work done only for them is not recorded.
    pub fn with_dumps(ctx: &Arc<GpuContext>, weights: &Weights, frame: &Frame) -> Result<Self> {
        Self::build(ctx, weights, &GpuWeights::new(), frame, true)
    }

    /// Whether this engine keeps every dump ([`Engine::with_dumps`]).
    pub fn has_dumps(&self) -> bool {
        self.dumps
    }

    fn build(
        ctx: &Arc<GpuContext>,
        weights: &Weights,
        shared: &Arc<GpuWeights>,
        frame: &Frame,
        dumps: bool,
    ) -> Result<Self> {
        let config = weights
            .config
            .clone()
            .ok_or_else(|| Error::Config("weights carry no otdrive.config".into()))?;
        let (h, w) = frame.size()?;
        check_frame_size(h, w, ctx.max_binding_bytes(), &ctx.info.name)?;
        let mut g = GpuBackend::new(ctx, weights).with_weights(shared);
        if !dumps {
            g = g.dumping_only(&OUTPUTS);
        }
        frame::forward(&mut g, &config, frame)?;
        let model = g.finish()?;
        let slots = (0..IN_FLIGHT)
            .map(|_| Ok((model.read_back(ctx, &OUTPUTS)?, None)))
            .collect::<Result<_>>()?;
        Ok(Engine {
            ctx: Arc::clone(ctx),
            config,
            model,
            weights: Arc::clone(shared),
            template: template(frame),
            slots,
            next_ticket: 1,
            dumps,
        })
    }

    /// Whether `frame` has the size, normal source and depth intrinsics this engine
    /// was built for ([`Engine::run`] refuses any other).
    pub fn fits(&self, frame: &Frame) -> bool {
        template(frame) == self.template
    }

    /// The weights' device copies this engine reads (shared with the engines built with
    /// the same [`GpuWeights`]).
    pub fn gpu_weights(&self) -> &Arc<GpuWeights> {
        &self.weights
    }

    /// The context the engine runs on.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// Uploads `frame`, runs the plan and reads the output: [`Engine::submit`], then
    /// [`Engine::wait`].
    pub fn run(&mut self, frame: &Frame) -> Result<Output> {
        let t = self.submit(frame)?;
        self.wait(t)
    }

    /// Uploads `frame`, submits the plan and the copy of its outputs, and returns at
    /// once. Up to [`IN_FLIGHT`] frames may be submitted before the first is waited for;
    /// the upload and read-back of one then overlap the GPU work of the other.
    pub fn submit(&mut self, frame: &Frame) -> Result<Ticket> {
        if !self.fits(frame) {
            return Err(Error::Input(format!(
                "this engine was built for {:?}; frame is {:?}: build another Engine",
                self.template,
                template(frame)
            )));
        }
        let slot = self
            .slots
            .iter()
            .position(|(_, t)| t.is_none())
            .ok_or_else(|| {
                Error::Input(format!(
                    "{IN_FLIGHT} frames are already in flight: wait for one before submitting another"
                ))
            })?;
        self.model.set_input("frame.rgb", &frame.rgb)?;
        match &frame.normal {
            NormalSource::Png(t) => self.model.set_input("frame.normal", t)?,
            NormalSource::Depth { depth, .. } => self.model.set_input("frame.depth", depth)?,
        }
        self.model.run(&self.ctx)?;
        self.slots[slot].0.start(&self.ctx)?;
        let ticket = self.next_ticket;
        self.next_ticket += 1;
        self.slots[slot].1 = Some(ticket);
        Ok(Ticket(ticket))
    }

    /// Waits for the frame of `ticket` (not for frames submitted after it) and returns
    /// its output. A ticket already waited for, or from another engine, is an error.
    pub fn wait(&mut self, ticket: Ticket) -> Result<Output> {
        let slot = self
            .slots
            .iter()
            .position(|(_, t)| *t == Some(ticket.0))
            .ok_or_else(|| {
                Error::Input(format!(
                    "ticket {} is not in flight on this engine (already waited for, or another engine's)",
                    ticket.0
                ))
            })?;
        self.slots[slot].1 = None;
        let v = self.slots[slot].0.finish(&self.ctx)?;
        Ok(output(v))
    }

    /// Reads the outputs as the work submitted so far leaves them (after a profiled
    /// run, say), through a free slot; an error while [`IN_FLIGHT`] frames are in flight.
    pub fn read(&mut self) -> Result<Output> {
        let (rb, _) = self
            .slots
            .iter_mut()
            .find(|(_, t)| t.is_none())
            .ok_or_else(|| Error::Input("every read-back is in flight".into()))?;
        Ok(output(rb.read(&self.ctx)?))
    }

    /// Frames submitted and not yet waited for.
    pub fn in_flight(&self) -> usize {
        self.slots.iter().filter(|(_, t)| t.is_some()).count()
    }
}

/// An [`Output`] from the tensors of [`OUTPUTS`], in order.
fn output(v: Vec<HostTensor>) -> Output {
    let mut v = v.into_iter();
    let mut next = || v.next().expect("one tensor per name in OUTPUTS");
    Output {
        prob: next(),
        weather: next().data,
        light: next().data,
        road: next().data,
    }
}

#[cfg(test)]
#[path = "engine_tests.rs"]
mod tests;
