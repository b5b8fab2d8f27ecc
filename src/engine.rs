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
mod tests {
    use super::*;
    use crate::model::network;
    use crate::testing::gpu;

    fn input_message(e: Error) -> String {
        match e {
            Error::Input(m) => m,
            e => panic!("not Error::Input: {e:?}"),
        }
    }

    #[test]
    fn two_frames_in_flight_give_what_one_at_a_time_gives_and_tickets_are_checked() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 3);
        let frames = [1, 2, 3].map(|s| Frame::synthetic(45, 80, s));
        let mut e = Engine::new(gpu(), &weights, &frames[0]).unwrap();
        let want: Vec<Output> = frames.iter().map(|f| e.run(f).unwrap()).collect();
        // Two in flight, redeemed out of order; a third is refused until one is.
        let t1 = e.submit(&frames[0]).unwrap();
        let t2 = e.submit(&frames[1]).unwrap();
        assert_eq!(e.in_flight(), 2);
        let m = input_message(e.submit(&frames[2]).unwrap_err());
        assert!(m.contains("2 frames are already in flight"), "{m}");
        let id2 = t2.id();
        let got2 = e.wait(t2).unwrap();
        let t3 = e.submit(&frames[2]).unwrap();
        let got1 = e.wait(t1).unwrap();
        let got3 = e.wait(t3).unwrap();
        for (got, want) in [(&got1, &want[0]), (&got2, &want[1]), (&got3, &want[2])] {
            assert_eq!(got.prob.data, want.prob.data);
            assert_eq!(got.road, want.road);
        }
        // A ticket waited for, or never handed out, is refused.
        for id in [id2, 99] {
            let m = input_message(e.wait(Ticket::from_id(id)).unwrap_err());
            assert!(m.contains(&format!("ticket {id} is not in flight")), "{m}");
        }
        assert_eq!(e.in_flight(), 0);
        // A frame of another size is refused before anything is submitted.
        let m = input_message(e.submit(&Frame::synthetic(46, 80, 1)).unwrap_err());
        assert!(m.contains("build another Engine"), "{m}");
    }

    #[test]
    fn engines_sharing_weights_hold_one_copy_and_run_alike_on_two_threads() {
        // A context of its own, so that only these engines' bytes are counted.
        let ctx = Arc::new(GpuContext::new().unwrap());
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 5);
        let frame = Frame::synthetic(45, 80, 5);
        let shared = GpuWeights::new();
        let b0 = ctx.bytes_created();
        let mut a = Engine::with_weights(&ctx, &weights, &shared, &frame).unwrap();
        let b1 = ctx.bytes_created();
        let mut b = Engine::with_weights(&ctx, &weights, &shared, &frame).unwrap();
        let b2 = ctx.bytes_created();
        let mut alone = Engine::new(&ctx, &weights, &frame).unwrap();
        let b3 = ctx.bytes_created();
        eprintln!(
            "bytes: first engine {}, second sharing {}, weights {}",
            b1 - b0,
            b2 - b1,
            shared.bytes()
        );
        // The second engine allocates all that the first did but the weights; one
        // that does not share allocates as much as the first.
        assert!(shared.bytes() > 0);
        assert_eq!((b1 - b0) - (b2 - b1), shared.bytes());
        assert_eq!(b3 - b2, b1 - b0);
        let want = alone.run(&frame).unwrap();
        let (fa, fb) = (frame.clone(), frame.clone());
        let ta = std::thread::spawn(move || a.run(&fa).unwrap());
        let tb = std::thread::spawn(move || b.run(&fb).unwrap());
        for got in [ta.join().unwrap(), tb.join().unwrap()] {
            assert_eq!(got.prob.data, want.prob.data);
            assert_eq!(got.weather, want.weather);
        }
    }

    #[test]
    fn an_engine_moves_to_another_thread_and_fills_caller_buffers() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 3);
        let frame = Frame::synthetic(45, 80, 4);
        let mut e = Engine::new(gpu(), &weights, &frame).unwrap();
        let want = e.run(&frame).unwrap();
        let f = frame.clone();
        let got = std::thread::spawn(move || e.run(&f).unwrap())
            .join()
            .unwrap();
        assert_eq!(got.prob.data, want.prob.data);
        // Caller buffers, poisoned first.
        let n = 45 * 80;
        let mut p = vec![f32::NAN; n];
        got.probability_into(&mut p).unwrap();
        assert_eq!(p, got.prob.data[n..2 * n]);
        let mut mono = vec![7u8; n];
        got.mask_into(&mut mono).unwrap();
        for (i, &m) in mono.iter().enumerate() {
            assert_eq!(m, if got.traversable(i) { 255 } else { 0 });
        }
        let mut rgb = vec![7u8; 3 * n];
        got.overlay_into(&frame.rgb, &mut rgb).unwrap();
        // A traversable pixel is 55% itself and 45% green; any other is itself.
        for i in [0, n / 2, n - 1] {
            let px = &frame.rgb.data[3 * i..3 * i + 3];
            let green = got.traversable(i);
            for ch in 0..3 {
                let tint = [px[ch], [0.0, 255.0, 0.0][ch]][green as usize];
                assert_eq!(rgb[3 * i + ch], (0.55 * px[ch] + 0.45 * tint).round() as u8);
            }
        }
        let m = input_message(got.mask_into(&mut mono[1..]).unwrap_err());
        assert!(
            m.contains("mask: a buffer of 3599 for a 80x45 frame, which needs 3600"),
            "{m}"
        );
        let m = input_message(got.probability_into(&mut p[..10]).unwrap_err());
        assert!(m.contains("needs 3600"), "{m}");
        let m = input_message(got.overlay_into(&frame.rgb, &mut rgb[..9]).unwrap_err());
        assert!(m.contains("needs 10800"), "{m}");
    }

    /// Each input's and intermediate's bytes in a tiny plan for a frame of `h` x `w`.
    fn plan_bytes(w8: &Weights, h: usize, w: usize) -> Vec<(String, u64)> {
        let e = Engine::new(gpu(), w8, &Frame::synthetic(h, w, 0)).unwrap();
        e.model
            .plan
            .tensor_bytes()
            .map(|(l, b)| (l.to_string(), b))
            .collect()
    }

    #[test]
    fn frame_sized_buffers_stay_within_the_bytes_per_pixel_bound() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 1);
        // Two frames of 4x the pixels: the same plan, buffers that grow with the frame 4x.
        let (small, big) = (plan_bytes(&weights, 61, 97), plan_bytes(&weights, 122, 194));
        assert_eq!(small.len(), big.len());
        let mut worst = (0.0, String::new());
        for ((label, a), (_, b)) in small.iter().zip(&big) {
            if a == b {
                continue; // at the network's own resolution
            }
            // Padding to 4 bytes aside, a frame-sized buffer grows with the pixels.
            assert!(
                (*b as f64 - 4.0 * *a as f64).abs() <= 12.0,
                "`{label}`: {a} -> {b} bytes"
            );
            let per_pixel = *b as f64 / (122.0 * 194.0);
            if per_pixel > worst.0 {
                worst = (per_pixel, label.clone());
            }
        }
        eprintln!(
            "largest frame-sized buffer: `{}`, {:.2} bytes per pixel",
            worst.1, worst.0
        );
        // The bound is the largest such buffer, to within its 4-byte padding.
        assert!(worst.0 <= FRAME_BYTES_PER_PIXEL as f64 + 1e-3, "{worst:?}");
        assert!(
            worst.0 > FRAME_BYTES_PER_PIXEL as f64 - 0.5,
            "{worst:?}: the bound is loose"
        );
    }

    #[test]
    fn a_frame_past_the_adapters_buffers_is_refused_naming_the_largest_it_takes() {
        // lavapipe's 128 MiB binding limit and a 9000x9000 frame (issue 14).
        let e = check_frame_size(9000, 9000, 134217728, "llvmpipe").unwrap_err();
        let Error::FrameTooLarge {
            max_pixels,
            max_width,
            max_height,
            ..
        } = e
        else {
            panic!("{e:?}")
        };
        assert_eq!(max_pixels, 134217728 / FRAME_BYTES_PER_PIXEL);
        assert!(max_width * max_height <= max_pixels as usize && max_width == max_height);
        let text = e.to_string();
        assert!(
            text.contains("9000x9000") && text.contains("llvmpipe"),
            "{text}"
        );
        assert!(check_frame_size(720, 1280, 134217728, "llvmpipe").is_ok());
        // On this adapter, through Engine::new: one pixel row past its limit.
        let ctx = gpu();
        let w = 4096;
        let h = (ctx.max_binding_bytes() / FRAME_BYTES_PER_PIXEL) as usize / w + 1;
        if h * w > 40_000_000 {
            eprintln!("skipped: this adapter binds {} bytes; a frame past it would need more host memory than this test takes", ctx.max_binding_bytes());
            return;
        }
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 1);
        let frame = Frame::synthetic(h, w, 0);
        // Refused by the size check, which Engine::new runs before recording anything.
        let e = Engine::new(ctx, &weights, &frame).err().expect("refused");
        assert!(matches!(e, Error::FrameTooLarge { .. }), "{e}");
    }

    #[test]
    fn a_destroyed_device_is_device_lost_and_a_new_context_runs_the_same_frame() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 2);
        let frame = Frame::synthetic(45, 80, 0);
        // A context of its own: the shared one must outlive this test.
        let ctx = Arc::new(GpuContext::new().unwrap());
        let mut engine = Engine::new(&ctx, &weights, &frame).unwrap();
        let want = engine.run(&frame).unwrap();
        ctx.device.destroy();
        let e = engine.run(&frame).unwrap_err();
        assert!(matches!(e, Error::DeviceLost { .. }), "{e:?}");
        assert!(e.to_string().contains("new GpuContext"), "{e}");
        drop(engine);
        let fresh = Arc::new(GpuContext::new().unwrap());
        let got = Engine::new(&fresh, &weights, &frame)
            .unwrap()
            .run(&frame)
            .unwrap();
        // The same plan on the same adapter: the same bits.
        assert_eq!(got.prob.data, want.prob.data);
    }

    #[test]
    fn two_hundred_frames_through_one_engine_allocate_nothing_and_repeat_bit_for_bit() {
        // Issue 14's soak in CI (the 10,000-frame run is `cargo bench --bench soak`).
        let s = crate::testing::soak(200).unwrap();
        eprintln!("{s:?}");
        assert_eq!(s.mismatches, 0, "outputs changed for the same input");
        assert_eq!(s.buffers.0, s.buffers.1, "buffers created per frame");
        assert_eq!(s.bytes.0, s.bytes.1);
    }

    #[test]
    fn tiny_odd_and_depthless_frames_give_finite_maps_of_their_size() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &network::specs(&c), 3);
        let mut zero = Frame::synthetic(9, 14, 0);
        if let NormalSource::Depth { depth, .. } = &mut zero.normal {
            depth.data.fill(0.0); // no depth anywhere: D2NT's zero normals
        }
        for frame in [Frame::synthetic(1, 1, 0), Frame::synthetic(5, 7, 0), zero] {
            let (h, w) = frame.size().unwrap();
            let out = Engine::new(gpu(), &weights, &frame)
                .unwrap()
                .run(&frame)
                .unwrap();
            assert_eq!(out.prob.shape, [2, h, w]);
            assert!(out.prob.data.iter().all(|v| v.is_finite()), "{h}x{w}");
        }
    }
}
