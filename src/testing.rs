//! Support for tests and benchmarks: a seeded generator, one shared GPU context, and
//! comparisons of GPU output against the CPU reference.

use std::sync::{Arc, OnceLock};

use crate::gpu::{GpuContext, Plan, TensorId};
use crate::tensor::HostTensor;

/// Environment variable that fixes the seed of every test's random inputs.
pub const SEED_ENV: &str = "OTDRIVE_SEED";

/// The seed of the tests' random inputs: fixed (1) unless `OTDRIVE_SEED` names another,
/// or is `random` for a fresh one. Printed so a failure can be rerun.
pub fn seed() -> u64 {
    let s = match std::env::var(SEED_ENV).ok().as_deref() {
        None | Some("") => 1,
        Some("random") => {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0);
            t ^ (std::process::id() as u64).rotate_left(32)
        }
        Some(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("{SEED_ENV}={v:?}: a number or `random`")),
    };
    eprintln!("seed = {s} (rerun with {SEED_ENV}={s})");
    s
}

pub use crate::rng::Rng;

/// The context every test in a process shares (lavapipe in CI).
pub fn gpu() -> &'static Arc<GpuContext> {
    static CTX: OnceLock<Arc<GpuContext>> = OnceLock::new();
    CTX.get_or_init(|| {
        Arc::new(GpuContext::new().unwrap_or_else(|e| panic!("GPU tests need an adapter: {e}")))
    })
}

/// Error of `got` against `want`.
#[derive(Clone, Copy, Debug)]
pub struct Stats {
    /// ||got - want||_2 / ||want||_2
    pub rel_l2: f64,
    /// max |got - want|
    pub max_abs: f64,
    /// mean |got - want| over the finite elements of `got`
    pub mean_abs: f64,
    /// Elements of `got` that are NaN or infinite.
    pub non_finite: usize,
}

/// Compares two equally long arrays.
pub fn stats(got: &[f32], want: &[f32]) -> Stats {
    assert_eq!(got.len(), want.len(), "compared arrays differ in length");
    let (mut num, mut den, mut max_abs, mut sum_abs, mut non_finite) = (0f64, 0f64, 0f64, 0f64, 0);
    for (&g, &w) in got.iter().zip(want) {
        if !g.is_finite() {
            non_finite += 1;
            continue;
        }
        let d = (g as f64 - w as f64).abs();
        num += d * d;
        den += (w as f64) * (w as f64);
        max_abs = max_abs.max(d);
        sum_abs += d;
    }
    Stats {
        rel_l2: num.sqrt() / den.sqrt().max(1e-30),
        max_abs,
        mean_abs: sum_abs / (got.len() - non_finite).max(1) as f64,
        non_finite,
    }
}

/// Asserts `got` matches `want` within relative L2 `rel_l2` and absolute `max_abs`, with
/// no NaN (poisoned outputs left unwritten show up as NaN). Returns the stats.
pub fn assert_close(
    what: &str,
    got: &HostTensor,
    want: &HostTensor,
    rel_l2: f64,
    max_abs: f64,
) -> Stats {
    assert_eq!(got.shape, want.shape, "{what}: shapes differ");
    let s = stats(&got.data, &want.data);
    eprintln!(
        "{what}: rel_l2 {:.3e} (tol {rel_l2:.0e}), max_abs {:.3e} (tol {max_abs:.0e})",
        s.rel_l2, s.max_abs
    );
    assert_eq!(
        s.non_finite, 0,
        "{what}: {} non-finite outputs",
        s.non_finite
    );
    assert!(
        s.rel_l2 <= rel_l2,
        "{what}: rel_l2 {:.3e} > {rel_l2:.0e}",
        s.rel_l2
    );
    assert!(
        s.max_abs <= max_abs,
        "{what}: max_abs {:.3e} > {max_abs:.0e}",
        s.max_abs
    );
    s
}

/// Asserts that `got` and `want` have one shape and every element the same bits (two
/// kernels meant to compute exactly the same outputs).
pub fn assert_same_bits(what: &str, got: &HostTensor, want: &HostTensor) {
    assert_eq!(got.shape, want.shape, "{what}");
    let differ = got.data.iter().zip(&want.data);
    let n = differ.filter(|(a, b)| a.to_bits() != b.to_bits()).count();
    assert_eq!(n, 0, "{what}: {n} outputs whose bits differ");
}

/// LayerNorm weights of width `n`, f16-exact and off 1 and 0 so that both matter:
/// gamma 1 + N(0, 0.2), beta N(0, 0.2).
pub fn norm_weights(rng: &mut Rng, n: usize) -> (HostTensor, HostTensor) {
    let g = rng.tensor(&[n], 0.2, crate::tensor::DType::F32);
    let gamma = g.data.iter().map(|g| g + 1.0).collect::<Vec<_>>();
    let gamma = HostTensor::new(&[n], crate::tensor::DType::F16.round(&gamma));
    (gamma, rng.tensor(&[n], 0.2, crate::tensor::DType::F16))
}

/// The (mean, M2) of every [`crate::ops::matmul::STATS_COLS`]-column tile of `y`'s rows,
/// in f64: what the kernels that write row partials should write.
pub fn tile_stats(y: &HostTensor) -> HostTensor {
    use crate::ops::matmul::STATS_COLS;
    let n = *y.shape.last().unwrap();
    let tiles = n.div_ceil(STATS_COLS);
    let mut out = Vec::new();
    for row in y.data.chunks(n) {
        for tile in row.chunks(STATS_COLS) {
            let mean = tile.iter().map(|&v| v as f64).sum::<f64>() / tile.len() as f64;
            let m2: f64 = tile.iter().map(|&v| (v as f64 - mean).powi(2)).sum();
            out.extend([mean as f32, m2 as f32]);
        }
    }
    HostTensor::new(&[y.numel() / n, tiles, 2], out)
}

/// Poisons the plan's memory, writes the inputs, runs once and reads `out`.
pub fn run_plan(plan: &Plan, inputs: &[(TensorId, &HostTensor)], out: TensorId) -> HostTensor {
    run_plan_on(gpu(), plan, inputs, out)
}

/// [`run_plan`] on a context of the caller's (one whose buffer counters it reads).
pub fn run_plan_on(
    ctx: &GpuContext,
    plan: &Plan,
    inputs: &[(TensorId, &HostTensor)],
    out: TensorId,
) -> HostTensor {
    let [y] = run_plan_outputs_on(ctx, plan, inputs, [out]);
    y
}

/// [`run_plan`] reading several outputs of the one run.
pub fn run_plan_outputs<const N: usize>(
    plan: &Plan,
    inputs: &[(TensorId, &HostTensor)],
    outs: [TensorId; N],
) -> [HostTensor; N] {
    run_plan_outputs_on(gpu(), plan, inputs, outs)
}

fn run_plan_outputs_on<const N: usize>(
    ctx: &GpuContext,
    plan: &Plan,
    inputs: &[(TensorId, &HostTensor)],
    outs: [TensorId; N],
) -> [HostTensor; N] {
    plan.poison(ctx);
    for (id, t) in inputs {
        plan.write(ctx, *id, &t.data).expect("writing a test input");
    }
    plan.run(ctx).expect("running the plan");
    outs.map(|o| plan.read(ctx, o).expect("reading an output"))
}

/// A temporary folder for one test, `otdrive-{what}-{pid}`, created; the test removes it.
pub fn scratch_dir(what: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("otdrive-{what}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The numbers of array `key` of a JSON fixture, as f32.
pub fn json_f32s(fixture: &serde_json::Value, key: &str) -> Vec<f32> {
    fixture[key]
        .as_array()
        .unwrap_or_else(|| panic!("fixture has no array `{key}`"))
        .iter()
        .map(|x| x.as_f64().expect("a number") as f32)
        .collect()
}

/// The GEMM cores to test on the shared context: plain and tiled, and the cooperative
/// one where the adapter has it (Mesa 26's lavapipe, GPUs with tensor cores).
pub fn gemm_variants() -> Vec<crate::ops::gemm::Variant> {
    let mut v = vec![crate::ops::gemm::Variant::Plain];
    v.extend(fast_gemm_variants());
    v
}

/// The fast GEMM cores, for the real model's shapes: the tiled ones, and cooperative where
/// present.
pub fn fast_gemm_variants() -> Vec<crate::ops::gemm::Variant> {
    use crate::ops::gemm::Variant;
    let mut v = tiled_gemm_variants();
    if let Some(c) = gpu().coop {
        v.push(Variant::Coop(c));
    }
    v
}

/// The tiled GEMM cores this adapter runs: `Tiled`, and `TiledBroadcast` where its
/// subgroups are 8 wide.
pub fn tiled_gemm_variants() -> Vec<crate::ops::gemm::Variant> {
    use crate::ops::gemm::Variant;
    let mut v = vec![Variant::Tiled];
    if Variant::tiled(gpu()) == Variant::TiledBroadcast {
        v.push(Variant::TiledBroadcast);
    }
    v
}

/// The GEMM cores that take f32 operands: plain and the tiled ones.
pub fn f32_gemm_variants() -> Vec<crate::ops::gemm::Variant> {
    let mut v = vec![crate::ops::gemm::Variant::Plain];
    v.extend(tiled_gemm_variants());
    v
}

/// What [`soak`] saw: host memory, the context's buffers, and whether every frame's
/// output repeated its first run's bits.
#[derive(Debug)]
pub struct Soak {
    pub frames: usize,
    /// Resident set size in bytes before the first timed frame and after the last (Linux;
    /// 0 elsewhere).
    pub rss: (u64, u64),
    /// Buffers and bytes the context created before the first timed frame and after the
    /// last.
    pub buffers: (usize, usize),
    pub bytes: (u64, u64),
    /// Frames whose output differed from the same input's first output.
    pub mismatches: usize,
    pub seconds: f64,
}

/// Resident set size of this process in bytes (`/proc/self/statm`), 0 where unreadable.
pub fn rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<u64>().ok())
        .map_or(0, |pages| pages * 4096)
}

/// Runs `frames` tiny-config frames through one engine on a context of its own, two
/// different inputs in turn, and compares each output with that input's first.
pub fn soak(frames: usize) -> crate::Result<Soak> {
    use crate::model::{frame::Frame, network, weights::Weights};
    let c = crate::Config::tiny();
    let weights = Weights::synthetic(&c, &network::specs(&c), 11);
    let ctx = Arc::new(GpuContext::new()?);
    let inputs = [Frame::synthetic(45, 80, 1), Frame::synthetic(45, 80, 2)];
    let mut engine = crate::Engine::new(&ctx, &weights, &inputs[0])?;
    let first = [engine.run(&inputs[0])?, engine.run(&inputs[1])?];
    let (rss, buffers, bytes) = (rss_bytes(), ctx.buffers_created(), ctx.bytes_created());
    let t = std::time::Instant::now();
    let mut mismatches = 0;
    for i in 0..frames {
        let out = engine.run(&inputs[i % 2])?;
        let want = &first[i % 2];
        let same = out.prob.data == want.prob.data
            && (out.weather == want.weather && out.light == want.light && out.road == want.road);
        mismatches += usize::from(!same);
    }
    Ok(Soak {
        frames,
        rss: (rss, rss_bytes()),
        buffers: (buffers, ctx.buffers_created()),
        bytes: (bytes, ctx.bytes_created()),
        mismatches,
        seconds: t.elapsed().as_secs_f64(),
    })
}
