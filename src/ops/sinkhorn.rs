//! Sinkhorn for OT fusion, in the log domain on the GPU, reproducing the scaling form of
//! the reference (`models/segmentors/opt.py`, `SinkhornDistance`):
//!
//! ```text
//! u = v = 0;  K = exp(-C / eps)
//! repeat max_iter times:
//!     u = mu / (K v + 1e-8);  v = nu / (K^T u + 1e-8)
//!     stop if sum |u - u_prev| < thresh
//! pi = diag(u) K diag(v);  plan = pi / (row sums + 1e-8)
//! ```
//!
//! `log(K v + 1e-8)` is a logsumexp with the extra term `log(1e-8)`, so the log form is the
//! same computation while staying finite where `K` underflows. mu is uniform (1/N).
//! - `cost`: [N, M] f32 (M <= 8; OT-Drive has M = 2 text anchors), or [B, N, M]: B
//!   problems sharing `nu` (OT's RGB and normal branches), one workgroup each. `nu`: \[M]
//!   f32.
//! - Outputs: `plan` of `cost`'s shape, f32, row-normalised; `state` [(B,) N + M + 1]
//!   f32 holding each problem's `log u`, `log v` and the number of iterations run.

use crate::error::{shape_err, Result};
use crate::gpu::{Bind, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::{DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/sinkhorn.wgsl");

/// Most target atoms the kernel holds (its `MAX_M`).
pub const MAX_M: usize = 8;

/// Where v starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    /// v = 0, as the reference (needs delta > 0).
    Zero,
    /// v = 1, as POT's `sinkhorn_log`.
    Ones,
}

/// Parameters of the iteration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sinkhorn {
    pub eps: f32,
    /// Iteration cap.
    pub max_iter: u32,
    /// Stop when sum |u - u_prev| falls below this.
    pub thresh: f32,
    /// The `+ 1e-8` of both scaling steps; 0 drops it.
    pub delta: f32,
    /// The `+ 1e-8` of the plan's row normalisation.
    pub plan_delta: f32,
    pub init: Init,
}

impl Sinkhorn {
    /// The reference's settings: eps 0.05, 50 iterations, thresh 0.1, 1e-8 terms, v = 0.
    pub fn reference() -> Self {
        Sinkhorn {
            eps: 0.05,
            max_iter: 50,
            thresh: 0.1,
            delta: 1e-8,
            plan_delta: 1e-8,
            init: Init::Zero,
        }
    }
}

fn source() -> ShaderSource {
    ShaderSource::new("sinkhorn", "main", &[super::reduce_shader(), SHADER])
}

/// The one variant [`sinkhorn`] creates, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    vec![source()]
}

/// Records Sinkhorn on `cost` with target masses `nu`; returns (plan, state).
pub fn sinkhorn(
    pb: &mut PlanBuilder,
    cost: TensorId,
    nu: TensorId,
    opt: &Sinkhorn,
) -> Result<(TensorId, TensorId)> {
    let (shape, sn) = (pb.shape(cost).to_vec(), pb.shape(nu).to_vec());
    let (batch, sc) = match shape.len() {
        3 => (shape[0], shape[1..].to_vec()),
        _ => (1, shape.clone()),
    };
    let ok = sc.len() == 2
        && batch > 0
        && sc[0] > 0
        && (1..=MAX_M).contains(&sc[1])
        && sn == [sc[1]]
        && pb.dtype(cost) == DType::F32
        && pb.dtype(nu) == DType::F32;
    if !ok {
        return Err(shape_err(
            "sinkhorn",
            format!(
                "cost {shape:?} must be f32 [N, M] or [B, N, M] with 1 <= M <= {MAX_M}, \
                 and nu {sn:?} f32 [M]"
            ),
        ));
    }
    if opt.init == Init::Zero && opt.delta <= 0.0 || opt.eps <= 0.0 {
        return Err(shape_err(
            "sinkhorn",
            format!(
                "eps {} must be > 0, and v = 0 needs delta > 0 (got {})",
                opt.eps, opt.delta
            ),
        ));
    }
    let (n, m) = (sc[0], sc[1]);
    let label = format!("sinkhorn({})", pb.short(cost));
    let plan = pb.temp(&format!("{label}.plan"), &shape, DType::F32);
    let mut state_shape = shape[..shape.len() - 2].to_vec();
    state_shape.push(n + m + 1);
    let state = pb.temp(&format!("{label}.state"), &state_shape, DType::F32);
    let params = vec![
        n as u32,
        m as u32,
        opt.max_iter,
        (opt.init == Init::Ones) as u32,
        (1.0 / opt.eps).to_bits(),
        ((1.0 / n as f64).ln() as f32).to_bits(),
        (if opt.delta > 0.0 { opt.delta.ln() } else { 0.0 }).to_bits(),
        (opt.delta > 0.0) as u32,
        opt.thresh.to_bits(),
        opt.plan_delta.to_bits(),
    ];
    let binds = vec![
        Bind::Params(params),
        Bind::Read(cost),
        Bind::Read(nu),
        Bind::Write(state),
        Bind::Write(plan),
    ];
    pb.dispatch(&label, source(), binds, [batch as u32, 1, 1])?;
    Ok((plan, state))
}

/// A reference solution.
#[derive(Clone, Debug)]
pub struct Solution {
    pub u: Vec<f64>,
    pub v: Vec<f64>,
    pub iters: u32,
    /// [N, M], row-normalised with `plan_delta`.
    pub plan: Vec<f64>,
}

/// The reference's scaling form, literally, in f64 (underflows where exp(-C/eps) < 1e-308).
pub fn scaling_ref(cost: &HostTensor, nu: &[f32], opt: &Sinkhorn) -> Solution {
    let (n, m) = (cost.shape[0], cost.shape[1]);
    let k: Vec<f64> = cost
        .data
        .iter()
        .map(|&c| (-(c as f64) / opt.eps as f64).exp())
        .collect();
    let (mu, delta) = (1.0 / n as f64, opt.delta as f64);
    let mut u = vec![0f64; n];
    let mut v = vec![if opt.init == Init::Ones { 1.0 } else { 0.0 }; m];
    let mut iters = 0;
    for _ in 0..opt.max_iter {
        let prev = u.clone();
        for i in 0..n {
            u[i] = mu / ((0..m).map(|j| k[i * m + j] * v[j]).sum::<f64>() + delta);
        }
        for j in 0..m {
            v[j] = nu[j] as f64 / ((0..n).map(|i| k[i * m + j] * u[i]).sum::<f64>() + delta);
        }
        iters += 1;
        if u.iter().zip(&prev).map(|(a, b)| (a - b).abs()).sum::<f64>() < opt.thresh as f64 {
            break;
        }
    }
    let mut plan = vec![0f64; n * m];
    for i in 0..n {
        let row: Vec<f64> = (0..m).map(|j| u[i] * k[i * m + j] * v[j]).collect();
        let s: f64 = row.iter().sum();
        for j in 0..m {
            plan[i * m + j] = row[j] / (s + opt.plan_delta as f64);
        }
    }
    Solution { u, v, iters, plan }
}

/// The plans [`log_ref`] gives each problem of `cost` ([N, M], or a batch [B, N, M]
/// sharing `nu`), as f32 of `cost`'s shape: the CPU reference of [`sinkhorn`]'s plan.
pub fn plans_ref(cost: &HostTensor, nu: &[f32], opt: &Sinkhorn) -> HostTensor {
    let (n, m) = (
        cost.shape[cost.shape.len() - 2],
        cost.shape[cost.shape.len() - 1],
    );
    let plan = cost
        .data
        .chunks(n * m)
        .flat_map(|c| log_ref(&HostTensor::new(&[n, m], c.to_vec()), nu, opt).plan)
        .map(|p| p as f32)
        .collect();
    HostTensor::new(&cost.shape, plan)
}

/// log(sum exp(xs) [+ delta]) in f64.
fn lse(xs: impl Iterator<Item = f64>, delta: f64) -> f64 {
    let xs: Vec<f64> = xs.collect();
    let mut mx = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if delta > 0.0 {
        mx = mx.max(delta.ln());
    }
    let mut s: f64 = xs.iter().map(|x| (x - mx).exp()).sum();
    if delta > 0.0 {
        s += (delta.ln() - mx).exp();
    }
    mx + s.ln()
}

/// The same iteration in the log domain, in f64: finite for any eps. The CPU executor's
/// Sinkhorn, and the GPU kernel's reference where the scaling form underflows.
pub fn log_ref(cost: &HostTensor, nu: &[f32], opt: &Sinkhorn) -> Solution {
    let (n, m) = (cost.shape[0], cost.shape[1]);
    let c = |i: usize, j: usize| cost.data[i * m + j] as f64 / opt.eps as f64;
    let (log_mu, delta) = ((1.0 / n as f64).ln(), opt.delta as f64);
    let mut f = vec![f64::NEG_INFINITY; n];
    let mut g = vec![
        if opt.init == Init::Ones {
            0.0
        } else {
            f64::NEG_INFINITY
        };
        m
    ];
    let mut iters = 0;
    for _ in 0..opt.max_iter {
        let prev = f.clone();
        for (i, fi) in f.iter_mut().enumerate() {
            *fi = log_mu - lse((0..m).map(|j| g[j] - c(i, j)), delta);
        }
        for j in 0..m {
            g[j] = (nu[j] as f64).ln() - lse((0..n).map(|i| f[i] - c(i, j)), delta);
        }
        iters += 1;
        if f.iter()
            .zip(&prev)
            .map(|(a, b)| (a.exp() - b.exp()).abs())
            .sum::<f64>()
            < opt.thresh as f64
        {
            break;
        }
    }
    let mut plan = vec![0f64; n * m];
    for i in 0..n {
        let row: Vec<f64> = (0..m).map(|j| (f[i] + g[j] - c(i, j)).exp()).collect();
        let s: f64 = row.iter().sum();
        for j in 0..m {
            plan[i * m + j] = row[j] / (s + opt.plan_delta as f64);
        }
    }
    Solution {
        u: f.iter().map(|x| x.exp()).collect(),
        v: g.iter().map(|x| x.exp()).collect(),
        iters,
        plan,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{gpu, json_f32s, run_plan, seed, stats, Rng};

    fn random_problem(n: usize, m: usize, rng: &mut Rng) -> (HostTensor, Vec<f32>) {
        // Costs 1 - cos in [0, 2]; nu a soft-union prior: positive, summing to 1.
        let cost = HostTensor::new(&[n, m], (0..n * m).map(|_| 2.0 * rng.uniform()).collect());
        let raw: Vec<f32> = (0..m).map(|_| 0.1 + rng.uniform()).collect();
        let total: f32 = raw.iter().sum();
        (cost, raw.iter().map(|x| x / total).collect())
    }

    /// Runs the kernel; returns (plan, u, v, iterations).
    fn run_gpu(
        cost: &HostTensor,
        nu: &[f32],
        opt: &Sinkhorn,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>, u32) {
        let (n, m) = (cost.shape[0], cost.shape[1]);
        let mut pb = PlanBuilder::new(gpu());
        let ci = pb.input("cost", &cost.shape, DType::F32);
        let ni = pb.input("nu", &[m], DType::F32);
        let (plan, state) = sinkhorn(&mut pb, ci, ni, opt).unwrap();
        pb.keep(plan);
        pb.keep(state);
        let built = pb.finish().unwrap();
        let nu_t = HostTensor::new(&[m], nu.to_vec());
        let p = run_plan(&built, &[(ci, cost), (ni, &nu_t)], plan);
        let s = built.read(gpu(), state).unwrap().data;
        let u = s[..n].iter().map(|f| f.exp()).collect();
        let v = s[n..n + m].iter().map(|g| g.exp()).collect();
        (p.data, u, v, s[n + m] as u32)
    }

    fn as_f32(x: &[f64]) -> Vec<f32> {
        x.iter().map(|&v| v as f32).collect()
    }

    #[test]
    fn sinkhorn_matches_scaling_form_with_1e8_terms() {
        // Acceptance: 1e-5 relative against the f64 scaling form, at the OT levels' sizes.
        let mut rng = Rng::new(seed());
        for n in [256, 1024, 4096, 777] {
            let (cost, nu) = random_problem(n, 2, &mut rng);
            let opt = Sinkhorn::reference();
            let want = scaling_ref(&cost, &nu, &opt);
            let (plan, u, v, iters) = run_gpu(&cost, &nu, &opt);
            assert_eq!(iters, want.iters, "N = {n}: iterations");
            for (what, got, want) in [
                ("plan", plan, as_f32(&want.plan)),
                ("u", u, as_f32(&want.u)),
                ("v", v, as_f32(&want.v)),
            ] {
                let s = stats(&got, &want);
                eprintln!(
                    "N = {n}, {iters} iterations, {what}: rel_l2 {:.2e}",
                    s.rel_l2
                );
                assert_eq!(s.non_finite, 0, "{what}");
                assert!(
                    s.rel_l2 <= 1e-5,
                    "N = {n}: {what} rel_l2 {:.2e} > 1e-5",
                    s.rel_l2
                );
            }
        }
    }

    #[test]
    fn a_batch_solves_each_problem_as_alone() {
        // OT's two branches at p2 (4096 pixels, 2 anchors) sharing nu, and an odd 777 x 3
        // pair: each problem's plan and iteration count against the f64 scaling form, at
        // the single problem's bound (1e-5 relative).
        let mut rng = Rng::new(seed());
        for (n, m) in [(4096, 2), (777, 3)] {
            let (a, nu) = random_problem(n, m, &mut rng);
            let (b, _) = random_problem(n, m, &mut rng);
            let both = HostTensor::new(&[2, n, m], [a.data.clone(), b.data.clone()].concat());
            let opt = Sinkhorn::reference();
            let mut pb = PlanBuilder::new(gpu());
            let ci = pb.input("cost", &[2, n, m], DType::F32);
            let ni = pb.input("nu", &[m], DType::F32);
            let (plan, state) = sinkhorn(&mut pb, ci, ni, &opt).unwrap();
            assert_eq!(
                (pb.shape(plan), pb.shape(state)),
                (&[2, n, m][..], &[2, n + m + 1][..])
            );
            pb.keep(plan);
            pb.keep(state);
            let built = pb.finish().unwrap();
            let nu_t = HostTensor::new(&[m], nu.clone());
            let got = run_plan(&built, &[(ci, &both), (ni, &nu_t)], plan);
            let s = built.read(gpu(), state).unwrap().data;
            for (i, cost) in [a, b].iter().enumerate() {
                let want = scaling_ref(cost, &nu, &opt);
                assert_eq!(s[i * (n + m + 1) + n + m] as u32, want.iters, "problem {i}");
                let st = stats(&got.data[i * n * m..][..n * m], &as_f32(&want.plan));
                eprintln!(
                    "batch of 2, N = {n}, problem {i}: plan rel_l2 {:.2e}",
                    st.rel_l2
                );
                assert!(st.rel_l2 <= 1e-5, "problem {i}: rel_l2 {:.2e}", st.rel_l2);
            }
            let reference = plans_ref(&both, &nu, &opt);
            assert_eq!(reference.shape, vec![2, n, m]);
            assert!(stats(&got.data, &reference.data).rel_l2 <= 1e-5);
        }
    }

    #[test]
    fn early_stop_is_tested_on_the_gpu() {
        // u drifts upward by a few percent per iteration under the 1e-8 terms, so sum |du|
        // falls slowly (about 4e4 at iteration 50 for this size); a threshold of 1e5 stops
        // the iteration early, and the kernel must stop at the same iteration.
        let mut rng = Rng::new(seed());
        let (cost, nu) = random_problem(300, 2, &mut rng);
        let opt = Sinkhorn {
            thresh: 1e5,
            eps: 0.5,
            ..Sinkhorn::reference()
        };
        let want = scaling_ref(&cost, &nu, &opt);
        assert!(
            want.iters > 1 && want.iters < opt.max_iter,
            "the case must stop early: {}",
            want.iters
        );
        let (plan, _, _, iters) = run_gpu(&cost, &nu, &opt);
        assert_eq!(iters, want.iters);
        assert!(stats(&plan, &as_f32(&want.plan)).rel_l2 <= 1e-5);
    }

    #[test]
    fn log_reference_equals_scaling_form_where_neither_underflows() {
        let mut rng = Rng::new(seed());
        let (cost, nu) = random_problem(500, 3, &mut rng);
        let opt = Sinkhorn::reference();
        let (a, b) = (scaling_ref(&cost, &nu, &opt), log_ref(&cost, &nu, &opt));
        assert_eq!(a.iters, b.iters);
        for (x, y) in a.plan.iter().zip(&b.plan).chain(a.u.iter().zip(&b.u)) {
            assert!((x - y).abs() <= 1e-9 * y.abs().max(1e-12), "{x} vs {y}");
        }
    }

    #[test]
    fn stays_finite_where_the_f32_scaling_form_underflows() {
        // eps = 1e-3 and costs in [0, 2]: exp(-C/eps) is below f32's smallest value for
        // C > 0.104, so the scaling form in f32 loses every such entry of K.
        let mut rng = Rng::new(seed());
        let (cost, nu) = random_problem(1024, 2, &mut rng);
        let opt = Sinkhorn {
            eps: 1e-3,
            ..Sinkhorn::reference()
        };
        let k_f32: Vec<f32> = cost.data.iter().map(|&c| (-c / opt.eps).exp()).collect();
        let zeros = k_f32.iter().filter(|&&k| k == 0.0).count();
        eprintln!(
            "{zeros} of {} entries of K underflow to 0 in f32",
            k_f32.len()
        );
        assert!(zeros > k_f32.len() / 2, "the case must show the underflow");
        // Where a row of K vanishes entirely, the scaling form gives that pixel no plan at
        // all: pi_i = u_i * 0 * v = 0, a row of zeros instead of a distribution.
        let dead_rows = (0..1024)
            .filter(|&i| k_f32[2 * i] == 0.0 && k_f32[2 * i + 1] == 0.0)
            .count();
        eprintln!("{dead_rows} of 1024 rows of K vanish in f32");
        assert!(dead_rows > 0, "some rows of K must vanish entirely");
        let want = log_ref(&cost, &nu, &opt);
        let (plan, _, _, _) = run_gpu(&cost, &nu, &opt);
        let s = stats(&plan, &as_f32(&want.plan));
        eprintln!(
            "eps 1e-3: plan rel_l2 {:.2e} against the f64 log-domain reference",
            s.rel_l2
        );
        assert_eq!(s.non_finite, 0);
        // The same bound as at eps = 0.05: f32 log-domain state, one rounding per step.
        assert!(s.rel_l2 <= 1e-5, "rel_l2 {:.2e}", s.rel_l2);
    }

    #[test]
    fn converges_to_pots_sinkhorn_log_without_cap_and_1e8_terms() {
        // tests/fixtures/sinkhorn_pot.json: tools/make_sinkhorn_fixture.py, ot.sinkhorn_log
        // run to convergence (stopThr 1e-12) on a 64 x 2 cosine cost.
        let text = include_str!("../../tests/fixtures/sinkhorn_pot.json");
        let fx: serde_json::Value = serde_json::from_str(text).unwrap();
        let nums = |k: &str| json_f32s(&fx, k);
        let (n, m) = (
            fx["n"].as_u64().unwrap() as usize,
            fx["m"].as_u64().unwrap() as usize,
        );
        let cost = HostTensor::new(&[n, m], nums("cost"));
        let (nu, pot_plan) = (nums("nu"), nums("plan"));
        let opt = Sinkhorn {
            eps: fx["eps"].as_f64().unwrap() as f32,
            max_iter: 100_000,
            thresh: 1e-6,
            delta: 0.0,
            plan_delta: 0.0,
            init: Init::Ones,
        };
        let (plan, _, _, iters) = run_gpu(&cost, &nu, &opt);
        // POT's plan rows sum to mu = 1/N; ours are row-normalised.
        let want: Vec<f32> = pot_plan.iter().map(|p| p * n as f32).collect();
        let s = stats(&plan, &want);
        eprintln!(
            "{iters} iterations; plan vs POT: rel_l2 {:.2e}, max_abs {:.2e}",
            s.rel_l2, s.max_abs
        );
        assert!(iters < opt.max_iter, "must converge before the cap");
        assert!(
            s.rel_l2 <= 1e-4 && s.non_finite == 0,
            "rel_l2 {:.2e}",
            s.rel_l2
        );
    }

    #[test]
    fn bad_shapes_are_errors() {
        let mut pb = PlanBuilder::new(gpu());
        let c = pb.input("c", &[10, 9], DType::F32);
        let nu = pb.input("nu", &[9], DType::F32);
        let e = sinkhorn(&mut pb, c, nu, &Sinkhorn::reference())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("sinkhorn:") && e.contains("[10, 9]"), "{e}");
    }
}
