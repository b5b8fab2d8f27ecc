//! The network on both executors: every dumped tensor of a frame, GPU plan vs CPU
//! reference, on the tiny config and (one frame each) at real size.

use std::collections::BTreeMap;

use super::*;
use crate::model::backend::Backend;
use crate::model::cpu::CpuBackend;
use crate::model::flops_tests;
use crate::model::frame::{self, Frame, NormalSource};
use crate::model::golden_tests as golden;
use crate::model::gpu::GpuBackend;
use crate::model::precision::Precision;
use crate::model::weights::Weights;
use crate::ops::d2nt::Version;
use crate::tensor::{DType, HostTensor};
use crate::testing::{assert_close, gpu, seed, stats, Rng};

type Dumps = BTreeMap<String, HostTensor>;

/// A frame of the original size that the final map is resized to (not square, odd).
const FRAME: (usize, usize) = (45, 80);

/// What one test frame feeds the network.
pub(crate) enum Input {
    /// Random already-normalised [3, S, S] inputs (every input value the kernels may see).
    Prepared(HostTensor, HostTensor),
    /// A camera frame: preprocessing (and D2NT) on the executor.
    Camera(Frame),
}

/// Random normalised inputs for `c`.
fn prepared(c: &Config) -> Input {
    let mut rng = Rng::new(seed());
    let s = c.image_size;
    Input::Prepared(
        rng.tensor(&[3, s, s], 1.0, DType::F16),
        rng.tensor(&[3, s, s], 0.3, DType::F16),
    )
}

/// A synthetic camera frame of `size` with depth (sky missing), its colours and D2NT
/// version drawn from the test seed.
fn camera(size: (usize, usize)) -> Input {
    let mut f = Frame::synthetic(size.0, size.1, seed());
    if let NormalSource::Depth { version, .. } = &mut f.normal {
        *version = [Version::Basic, Version::V2, Version::V3][(seed() % 3) as usize];
    }
    Input::Camera(f)
}

/// Records the network on `input`.
fn record<B: Backend>(be: &mut B, c: &Config, input: &Input) {
    match input {
        Input::Prepared(rgb, normal) => {
            let x = be.input("rgb", rgb, DType::F16).unwrap();
            let n = be.input("normal", normal, DType::F16).unwrap();
            forward(be, c, &x, &n, FRAME).unwrap();
        }
        Input::Camera(f) => {
            frame::forward(be, c, f).unwrap();
        }
    }
}

/// Builds the GPU plan on `ctx`, poisons its memory, runs one frame and reads the dumps.
pub(crate) fn gpu_frame(ctx: &crate::GpuContext, c: &Config, w: &Weights, input: &Input) -> Dumps {
    gpu_frame_with(ctx, c, w, input, Precision::for_context(ctx))
}

/// [`gpu_frame`] with the f32 steps `p` instead of the default.
pub(crate) fn gpu_frame_with(
    ctx: &crate::GpuContext,
    c: &Config,
    w: &Weights,
    input: &Input,
    p: Precision,
) -> Dumps {
    let mut g = GpuBackend::new(ctx, w).with_precision(p);
    record(&mut g, c, input);
    let model = g.finish().unwrap();
    let coop = model.plan.paths().filter(|(_, coop)| *coop).count();
    eprintln!(
        "{} dispatches, {coop} on cooperative matrices ({}); {:.1} MiB of plan memory",
        model.plan.dispatches(),
        ctx.coop_reason,
        model.plan.total_bytes() as f64 / (1 << 20) as f64
    );
    // Every GEMM with f16 operands takes the cooperative core where the adapter has one.
    assert_eq!(coop > 0, ctx.coop.is_some(), "{}", ctx.coop_reason);
    check_flops(c, &model.plan);
    model.plan.poison(ctx);
    if ctx.has_timestamps() {
        // The frame itself, timed per dispatch: GPU milliseconds per stage, for the record.
        model.write_inputs(ctx).unwrap();
        let ms = model.plan.run_profiled_stages(ctx).unwrap();
        let line: Vec<String> = ms.iter().map(|(s, t)| format!("{s} {t:.0}")).collect();
        eprintln!("GPU ms per stage: {}", line.join(", "));
    } else {
        model.run(ctx).unwrap();
    }
    model.read_dumps(ctx).unwrap()
}

/// The plan's FLOP counter (what `otdrive-bench` reports) against the closed-form count
/// from the config, stage by stage.
fn check_flops(c: &Config, plan: &crate::gpu::Plan) {
    let counted = flops_tests::per_stage(plan.dispatch_flops().filter(|&(_, f)| f > 0));
    assert_eq!(
        counted,
        flops_tests::flops_by_stage(c),
        "FLOPs per stage: plan, config"
    );
    assert_eq!(plan.flops(), flops_tests::flops_from_config(c));
}

pub(crate) fn cpu_frame(c: &Config, w: &Weights, input: &Input) -> Dumps {
    let mut cpu = CpuBackend::new(w);
    record(&mut cpu, c, input);
    cpu.dumps
}

/// How a dump is compared.
#[derive(Debug, PartialEq)]
enum Kind {
    /// Issue 3: probabilities within 1e-3 absolute.
    Probability,
    /// Issue 10: the final map (`seg.prob`) and the semantic map before its resize
    /// (`seg.logits128`) within 5e-3 absolute, argmax agreeing on at least 99.9% (issue
    /// 4's 1e-2 and 99.5%, halved by the f32 steps of `model::precision`; see
    /// `golden::MAP_F16`), or within what the last prediction's measured errors account
    /// for ([`output_bound`]) where that is larger, as synthetic weights' larger mask
    /// logits make it at real size.
    Output,
    /// Class logits [Q, C + 1] within 1e-2 + 5e-3 max|logit| (a normwise mixed bound with
    /// the features' relative one): near zero 1e-2 absolute, which moves a softmax
    /// probability by at most 2.5e-3 (rel-L2 of six logits near zero says little). A
    /// logit's error scales with |h| |w| of its head, not with its own value, so where
    /// trained-like weights make logits large (~9) a small one among them is off by ~1e-2.
    Logits,
    /// Score maps, cosines in [-1, 1]: within 5e-3 absolute. A cosine moves by about the
    /// relative errors of its two vectors, so the features' 5e-3 applies absolutely
    /// (rel-L2 of cosines near 0, as random weights give, says little).
    Cosine,
    /// The OT target masses nu: within 1e-3 absolute, or within what the measured error
    /// of the score maps s accounts for. With two anchors a pixel's share is
    /// softmax(log softmax(s / T) / T) = sigmoid((s1 - s0) / T^2), whose slope is at most
    /// 1 / (4 T^2), so |d nu| <= max |d s| / (2 T^2): 50x the score error at T = 0.1.
    /// On the tiny config's 8x8 grid that reaches 1.8e-3 (seen over many seeds).
    Mass,
    /// Issues 3 and 4: features within rel-L2 5e-3. Transport plans count as features: a
    /// plan entry moves by about plan (1 - plan) dC / eps, so the f16 features' cost error
    /// (~1e-3) is amplified 20-fold at eps 0.05.
    Feature,
}

fn kind(name: &str) -> Kind {
    if name.starts_with("seg.") {
        Kind::Output
    } else if name.starts_with("score.") {
        Kind::Cosine
    } else if name.starts_with("ot.") && name.ends_with(".nu") {
        Kind::Mass
    } else if name.starts_with("dec.") && name.ends_with(".class") {
        Kind::Logits
    } else if name.starts_with("sag.") && name != "sag.anchor" {
        Kind::Probability
    } else {
        Kind::Feature
    }
}

/// Share of pixels where channel 1 > channel 0 agrees between two [2, H, W] maps.
pub(crate) fn argmax_agreement(a: &HostTensor, b: &HostTensor) -> f64 {
    let n = a.numel() / 2;
    let same = (0..n)
        .filter(|&i| (a.data[n + i] > a.data[i]) == (b.data[n + i] > b.data[i]))
        .count();
    same as f64 / n as f64
}

/// `reference`'s dumps with the transformer decoder's (`dec.*`, `seg.*`) replaced by the
/// CPU reference's decoder run on `reference`'s own inputs to it (`pixel.*`,
/// `text.refined`), every attention-mask decision made on `decider`'s `dec.{i}.mask`
/// (`CpuBackend::deciding_as`). Where the two runs decide alike this is `reference`'s
/// decoder again, to f32 rounding; where their rounding put an entry on either side of
/// sigmoid 0.5, `decider` can be compared with it with no flipped entry between them.
pub(crate) fn with_decisions_of(
    c: &Config,
    w: &Weights,
    reference: &Dumps,
    decider: &Dumps,
) -> Dumps {
    let mut cpu = CpuBackend::new(w).deciding_as(decider);
    let sizes = pixel_decoder::level_sizes(c);
    let memory = sizes.iter().enumerate().map(|(l, &(h, ww))| {
        let map = &reference[&format!("pixel.memory.{l}")]; // [width, h, ww]
        let map = cpu.reshape(map, &[map.shape[0], h * ww]).unwrap();
        cpu.transpose(&map, &[h * ww, map.shape[0]]).unwrap()
    });
    let px = pixel_decoder::PixelOut {
        mask_features: reference["pixel.mask_features"].clone(),
        memory: memory.collect::<Vec<_>>().try_into().unwrap(),
        sizes,
    };
    let seg = mask_decoder::forward(&mut cpu, c, &px, &reference["text.refined"]).unwrap();
    let frame = &reference["seg.prob"].shape;
    let prob = cpu
        .resize(&seg, (frame[1], frame[2]), Mode::Bilinear)
        .unwrap();
    cpu.dump("seg.prob", &prob).unwrap();
    let mut out = reference.clone();
    for (name, t) in cpu.dumps {
        assert!(
            out.insert(name.clone(), t).is_some(),
            "the decoder dumped `{name}` anew"
        );
    }
    out
}

/// What the last prediction's measured errors let the output maps move by: for
/// `seg = sum_q softmax(class_q)[c] sigmoid(mask_q)`, class logits off by at most d move
/// each softmax share s multiplicatively, within [s e^-2d, s e^2d], and mask logits off
/// by at most e move a sigmoid by at most e / 4, so a map entry moves by at most
/// `sum_q s_q[c] ((e^2d - 1) + e^2d e / 4)`, the largest over the classes c. The final
/// map is a bilinear resize of it (a convex combination) and moves by no more.
fn output_bound(c: &Config, got: &Dumps, want: &Dumps) -> f64 {
    let last = c.decode.decoder_layers;
    let (class, mask) = (format!("dec.{last}.class"), format!("dec.{last}.mask"));
    let d = stats(&got[&class].data, &want[&class].data).max_abs;
    let e = stats(&got[&mask].data, &want[&mask].data).max_abs;
    let cls = &want[&class];
    let width = cls.shape[1]; // C + 1, the last column "no object"
    let mut share = vec![0f64; width - 1];
    for row in cls.data.chunks(width) {
        let top = row.iter().fold(f32::MIN, |m, &x| m.max(x));
        let exp: Vec<f64> = row.iter().map(|&x| ((x - top) as f64).exp()).collect();
        let sum: f64 = exp.iter().sum();
        for (s, x) in share.iter_mut().zip(&exp) {
            *s += x / sum;
        }
    }
    let most = share.iter().fold(0f64, |m, &s| m.max(s));
    let grow = (2.0 * d).exp();
    most * ((grow - 1.0) + grow * e / 4.0)
}

/// The bounds of one comparison, by kind of dump (see [`Kind`]).
pub(crate) struct Bounds {
    pub feature: f64,
    pub probability: f64,
    pub cosine: f64,
    /// The floor of the nu bound.
    pub mass: f64,
    pub logits: f64,
    /// The output maps, the same bound as against the authors' golden.
    pub output: f64,
}

impl Bounds {
    /// The GPU plan (FP16 activations) against an f32 run: issues 3-5 and 10.
    pub const F16: Bounds = Bounds {
        feature: 5e-3,
        probability: 1e-3,
        cosine: 5e-3,
        mass: 1e-3,
        logits: 1e-2,
        output: golden::MAP_F16,
    };
    /// Two f32 runs (the CPU reference against PyTorch): issue 5's 1e-4 for every kind.
    pub const F32: Bounds = Bounds {
        feature: 1e-4,
        probability: 1e-4,
        cosine: 1e-4,
        mass: 1e-4,
        logits: 1e-4,
        output: golden::MAP_F32,
    };
}

/// Worst figures of a frame's comparison.
#[derive(Default)]
pub(crate) struct Worst {
    pub feature: (f64, String),
    pub probability: f64,
    pub mass: f64,
    pub cosine: f64,
    pub logits: f64,
    pub output: f64,
    pub agreement: f64,
    /// Flipped attention-mask entries per decoder layer.
    pub flips: Vec<usize>,
    /// Max-abs change of the reference's `seg.prob` when it decides as the compared run.
    pub flips_moved: f64,
}

/// Compares every dump of one frame with its kind's bound in `bounds`. Flipped mask entries
/// are counted first; where there are any, the decoder's dumps are compared with `want`'s
/// decoder rerun on the CPU with `got`'s decisions ([`with_decisions_of`]), so that every
/// bound holds as it does without a flip, and what the flips moved in `want` is reported.
pub(crate) fn compare(
    c: &Config,
    weights: &Weights,
    got: &Dumps,
    want: &Dumps,
    bounds: &Bounds,
) -> Worst {
    let t_ot = weights.scalar("ot_score_prior_temperature").unwrap() as f64;
    let score_err = ["score.rgb", "score.sne"]
        .iter()
        .map(|n| stats(&got[*n].data, &want[*n].data).max_abs)
        .fold(0.0, f64::max);
    let mass_bound = bounds.mass.max(score_err / (2.0 * t_ot * t_ot));
    eprintln!("score maps max-abs {score_err:.2e}: nu bound {mass_bound:.2e}");
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    let flips = golden::flipped_mask_entries(c, got, want);
    eprintln!("flipped attention-mask entries per decoder layer: {flips:?}");
    let decided;
    let mut moved = 0.0;
    let want = if flips.iter().any(|&f| f > 0) {
        decided = with_decisions_of(c, weights, want, got);
        moved = stats(&decided["seg.prob"].data, &want["seg.prob"].data).max_abs;
        eprintln!(
            "the decoder is compared with the reference's decoder deciding as this run did; \
             that moved the reference's seg.prob by max-abs {moved:.2e}"
        );
        &decided
    } else {
        want
    };
    let map_bound = bounds.output.max(output_bound(c, got, want));
    eprintln!(
        "output maps bound {map_bound:.2e} (the larger of {:.0e} and what the last \
         prediction's errors allow)",
        bounds.output
    );
    let mut w = Worst {
        flips,
        flips_moved: moved,
        agreement: 1.0,
        ..Default::default()
    };
    for (name, b) in want {
        let a = &got[name];
        match kind(name) {
            Kind::Cosine => {
                let s = assert_close(name, a, b, f64::INFINITY, bounds.cosine);
                w.cosine = w.cosine.max(s.max_abs);
            }
            Kind::Mass => {
                let s = assert_close(name, a, b, f64::INFINITY, mass_bound);
                w.mass = w.mass.max(s.max_abs);
            }
            Kind::Probability => {
                w.probability = w
                    .probability
                    .max(assert_close(name, a, b, 1.0, bounds.probability).max_abs)
            }
            Kind::Output => {
                let s = stats(&a.data, &b.data);
                let agree = argmax_agreement(a, b);
                let bound = map_bound;
                eprintln!(
                    "{name}: max_abs {:.3e} (tol {bound:.2e}), argmax agreement {:.4}% (tol 99.9%)",
                    s.max_abs,
                    100.0 * agree
                );
                assert_eq!(s.non_finite, 0, "{name}: non-finite outputs");
                assert!(
                    s.max_abs <= bound,
                    "{name}: max_abs {:.3e} > {bound:.2e}",
                    s.max_abs
                );
                assert!(
                    agree >= golden::MIN_AGREEMENT,
                    "{name}: argmax agreement {agree}"
                );
                w.output = w.output.max(s.max_abs);
                w.agreement = w.agreement.min(agree);
            }
            Kind::Logits => {
                let (atol, rtol) = (bounds.logits, bounds.feature);
                let s = stats(&a.data, &b.data);
                let scale = b.data.iter().fold(0f64, |m, y| m.max(y.abs() as f64));
                let bound = atol + rtol * scale;
                eprintln!(
                    "{name}: max_abs {:.3e} (tol {atol:.0e} + {rtol:.0e} x {scale:.2} = {bound:.2e})",
                    s.max_abs
                );
                assert!(
                    s.non_finite == 0 && s.max_abs <= bound,
                    "{name}: max_abs {:.3e} > {bound:.2e}",
                    s.max_abs
                );
                w.logits = w.logits.max(s.max_abs);
            }
            Kind::Feature => {
                let rel = assert_close(name, a, b, bounds.feature, f64::INFINITY).rel_l2;
                if rel > w.feature.0 {
                    w.feature = (rel, name.clone());
                }
            }
        }
    }
    eprintln!(
        "worst feature rel-L2 {:.2e} ({}), worst probability max-abs {:.2e}, nu max-abs {:.2e}, score max-abs {:.2e}, \
         class logits \
         max-abs {:.2e}, output max-abs {:.2e}, argmax agreement {:.3}%, flipped mask \
         entries {:?} (moving the reference's seg.prob by {:.2e})",
        w.feature.0,
        w.feature.1,
        w.probability,
        w.mass,
        w.cosine,
        w.logits,
        w.output,
        100.0 * w.agreement,
        w.flips,
        w.flips_moved
    );
    w
}

#[test]
fn tiny_network_gpu_plan_matches_cpu_reference_for_every_dump() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &specs(&c), 3);
    let input = prepared(&c);
    let got = gpu_frame(gpu(), &c, &weights, &input);
    let want = cpu_frame(&c, &weights, &input);
    let names = [
        "input.rgb",
        "rgb.block2", // the tiny config's feature block
        "ot.l2.plan_rgb",
        "text.refined",
        "pixel.memory.2",
        "pixel.mask_features",
        "dec.0.mask",
        "dec.3.class",
        "seg.logits128",
        "seg.prob",
    ];
    for n in names {
        assert!(want.contains_key(n), "no dump `{n}`");
    }
    assert_eq!(want["seg.prob"].shape, [2, FRAME.0, FRAME.1]);
    assert_eq!(want["pixel.mask_features"].shape, [32, 32, 32]);
    let _ = compare(&c, &weights, &got, &want, &Bounds::F16);
}

#[test]
fn tiny_camera_frame_gpu_matches_cpu_reference_for_every_dump() {
    // Preprocessing and D2NT on each executor, then the network.
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &specs(&c), 4);
    let input = camera(FRAME);
    let got = gpu_frame(gpu(), &c, &weights, &input);
    let want = cpu_frame(&c, &weights, &input);
    assert_eq!(want["input.normal"].shape, [3, 128, 128]);
    let _ = compare(&c, &weights, &got, &want, &Bounds::F16);
}

#[test]
fn the_decoder_rerun_reproduces_its_reference_and_decides_as_told() {
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &specs(&c), 6);
    let want = cpu_frame(&c, &weights, &prepared(&c));
    // Deciding as itself, the rerun is the reference's own decoder, bit for bit.
    let same = with_decisions_of(&c, &weights, &want, &want);
    for (name, t) in &want {
        assert_eq!(t.data, same[name].data, "{name} differs when rerun");
    }
    // Deciding on the negated first prediction hides the other keys: the first
    // prediction (made before any decision) stays, the next one moves.
    let mut decider = want.clone();
    let first = decider.get_mut("dec.0.mask").unwrap();
    first.data.iter_mut().for_each(|x| *x = -*x);
    let other = with_decisions_of(&c, &weights, &want, &decider);
    assert_eq!(other["dec.0.class"].data, want["dec.0.class"].data);
    assert_eq!(other["dec.0.mask"].data, want["dec.0.mask"].data);
    let moved = stats(&other["dec.1.class"].data, &want["dec.1.class"].data).max_abs;
    assert!(
        moved > 1e-3,
        "dec.1.class moved only {moved:.1e}: the decision was not taken"
    );
}

#[test]
fn running_the_network_again_allocates_nothing() {
    // A context of its own, so that only this model's buffers are counted.
    let ctx = crate::GpuContext::new().unwrap();
    let c = Config::tiny();
    let weights = Weights::synthetic(&c, &specs(&c), 5);
    let mut g = GpuBackend::new(&ctx, &weights);
    record(&mut g, &c, &camera(FRAME));
    let model = g.finish().unwrap();
    model.run(&ctx).unwrap();
    ctx.wait().unwrap();
    let (buffers, pipelines) = (ctx.buffers_created(), ctx.pipelines.len());
    for _ in 0..2 {
        model.run(&ctx).unwrap();
    }
    ctx.wait().unwrap();
    assert_eq!(
        ctx.buffers_created(),
        buffers,
        "frames after the first created buffers"
    );
    assert_eq!(
        ctx.pipelines.len(),
        pipelines,
        "frames after the first compiled pipelines"
    );
    eprintln!(
        "{} dispatches a frame, {buffers} buffers in all",
        model.plan.dispatches()
    );
}

/// The real-size frame both executors run once, shared by the real-size checks: the
/// authors' golden checkpoint and inputs (512x512 PNGs) where the folder is present,
/// else synthetic weights and an ORFD-sized 1280x720 frame with depth.
pub(crate) fn real_size_case() -> (Config, Weights, Input, Option<std::path::PathBuf>) {
    let c = Config::eva02_b16_512();
    match golden::find() {
        Some(dir) => {
            let w = golden::weights(&dir);
            assert_eq!(
                w.config.as_ref(),
                Some(&c),
                "the golden checkpoint converts to eva02_b16_512"
            );
            (c, w, Input::Camera(golden::frame(&dir)), Some(dir))
        }
        None => {
            eprintln!("skipped: authors' golden not found (set OTDRIVE_AUTHORS_GOLDEN); running synthetic weights on a 1280x720 frame instead");
            let w = Weights::synthetic(&c, &specs(&c), 7);
            (c, w, camera((720, 1280)), None)
        }
    }
}

#[test]
fn real_size_one_frame_per_executor_matches_each_other_and_the_authors() {
    // Issues 3 and 4: GPU plan vs CPU reference at real size, every dump; issue 5: both
    // against the authors' recorded forward pass (CPU rel-L2 1e-4 and final map 1e-4;
    // GPU features 1e-2); issue 10: the GPU's output maps within 5e-3 of the authors',
    // argmax agreeing on 99.9% (golden::MAP_F16).
    let (c, weights, input, golden_dir) = real_size_case();
    let t0 = std::time::Instant::now();
    let want = cpu_frame(&c, &weights, &input);
    let t_cpu = t0.elapsed();
    if let Some(dir) = &golden_dir {
        golden::compare(&c, dir, &want, 1e-4, golden::MAP_F32, "CPU");
    }
    let t1 = std::time::Instant::now();
    let got = gpu_frame(gpu(), &c, &weights, &input);
    eprintln!(
        "CPU reference {t_cpu:.1?}, GPU frame (with build) {:.1?}",
        t1.elapsed()
    );
    let _ = compare(&c, &weights, &got, &want, &Bounds::F16);
    if let Some(dir) = &golden_dir {
        golden::compare(&c, dir, &got, 1e-2, golden::MAP_F16, "GPU");
    }
}

#[test]
#[ignore = "a debugging aid: the CPU reference alone against the authors' golden (2 minutes)"]
fn authors_golden_cpu_reference_only() {
    let (c, weights, input, golden_dir) = real_size_case();
    let dir = golden_dir.expect("the authors' golden folder");
    golden::compare(
        &c,
        &dir,
        &cpu_frame(&c, &weights, &input),
        1e-4,
        golden::MAP_F32,
        "CPU",
    );
}
