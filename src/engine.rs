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
use crate::gpu::tensor::ReadBack;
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
    /// The outputs' read-back, made once: [`OUTPUTS`] in order.
    outputs: ReadBack,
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

impl<'c> Engine<'c> {
    /// Builds the plan for frames shaped like `frame` (size, normals or depth, and the
    /// depth's intrinsics and D2NT version). Weights are uploaded once, as f16. A frame
    /// larger than the adapter's buffers take is refused first ([`Error::FrameTooLarge`]),
    /// before any GPU call.
    pub fn new(ctx: &'c GpuContext, weights: &Weights, frame: &Frame) -> Result<Self> {
        let config = weights
            .config
            .clone()
            .ok_or_else(|| Error::Config("weights carry no otdrive.config".into()))?;
        let (h, w) = frame.size()?;
        check_frame_size(h, w, ctx.max_binding_bytes(), &ctx.info.name)?;
        let mut g = GpuBackend::new(ctx, weights);
        frame::forward(&mut g, &config, frame)?;
        let model = g.finish()?;
        let outputs = model.read_back(ctx, &OUTPUTS)?;
        Ok(Engine {
            ctx,
            config,
            model,
            template: template(frame),
            outputs,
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
        let mut v = self.outputs.read(self.ctx)?.into_iter();
        let mut next = || v.next().expect("one tensor per name in OUTPUTS");
        Ok(Output {
            prob: next(),
            weather: next().data,
            light: next().data,
            road: next().data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network;
    use crate::testing::gpu;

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
        let ctx = GpuContext::new().unwrap();
        let mut engine = Engine::new(&ctx, &weights, &frame).unwrap();
        let want = engine.run(&frame).unwrap();
        ctx.device.destroy();
        let e = engine.run(&frame).unwrap_err();
        assert!(matches!(e, Error::DeviceLost { .. }), "{e:?}");
        assert!(e.to_string().contains("new GpuContext"), "{e}");
        drop(engine);
        let fresh = GpuContext::new().unwrap();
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
