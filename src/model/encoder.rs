//! The encoder half of OT-Drive (DESIGN §1 steps 1-7): both backbones, the pyramid, the
//! Scene Anchor Generator, the context decoders, the score maps and OT fusion, up to the
//! fused multi-scale features the decode head reads.

use super::backend::Backend;
use super::weights::{Init, Spec};
use super::{backbone, context_decoder, ot_fusion, pyramid, scene_anchor};
use crate::config::Config;
use crate::error::Result;
use crate::ops::elementwise::Binary;
use crate::tensor::HostTensor;

/// Levels p1..p4 after fusion ([C, H, W]); the refined text T [anchors, E].
pub struct Encoded<T> {
    pub levels: [T; 4],
    pub text: T,
}

/// Every weight the encoder reads.
pub fn specs(c: &Config) -> Vec<Spec> {
    let e = c.backbone.embed_dim;
    let mut s = backbone::specs(c, "backbone");
    s.extend(backbone::specs(c, "sne_backbone"));
    s.extend(pyramid::specs(c));
    s.extend(scene_anchor::specs(c));
    s.extend(context_decoder::specs(c, "context_decoder"));
    s.extend(context_decoder::specs(c, "context_decoder_sne"));
    s.extend(ot_fusion::specs(c));
    // gamma and gamma_sne are trunc-normal(std 1) in the reference's init; never zero here.
    s.push(Spec::new("gamma", &[e], Init::Normal(1.0)));
    s.push(Spec::new("gamma_sne", &[e], Init::Normal(1.0)));
    s
}

/// Score map [anchors, G, G]: cosine of each visual embedding with each text row.
fn score_map<B: Backend>(be: &mut B, c: &Config, tokens: &B::T, text: &B::T) -> Result<B::T> {
    let g = c.grid();
    let s = be.cosine(tokens, text)?; // [G*G, anchors]
    be.transpose(&s, &[c.scene.anchors, g, g])
}

/// Runs the encoder on normalised inputs `rgb` and `normal` ([3, S, S] each) and dumps
/// every DESIGN §2 tensor of these stages.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    rgb: &HostTensor,
    normal: &HostTensor,
) -> Result<Encoded<B::T>> {
    c.validate()?;
    let x = be.input("input.rgb", rgb)?;
    let n = be.input("input.normal", normal)?;
    be.dump("input.rgb", &x)?;
    be.dump("input.normal", &n)?;
    let r = backbone::forward(be, c, "backbone", "rgb", &x)?;
    let s = backbone::forward(be, c, "sne_backbone", "sne", &n)?;
    let pr = pyramid::forward(be, c, "rgb", &r.feature, true)?;
    let ps = pyramid::forward(be, c, "sne", &s.feature, false)?;

    let anchor = scene_anchor::forward(be, c, &r.cls)?;
    let visual = be.concat_rows(&[&r.cls, &r.tokens])?;
    let visual_sne = be.concat_rows(&[&s.cls, &s.tokens])?;
    let d = context_decoder::forward(be, c, "context_decoder", &anchor, &visual)?;
    let d_sne = context_decoder::forward(be, c, "context_decoder_sne", &anchor, &visual_sne)?;
    let (gamma, gamma_sne) = (be.weight("gamma")?, be.weight("gamma_sne")?);
    let d = be.binary(&d, &gamma, Binary::Mul)?;
    let d_sne = be.binary(&d_sne, &gamma_sne, Binary::Mul)?;
    let text = be.binary(&anchor, &d, Binary::Add)?;
    let text = be.binary(&text, &d_sne, Binary::Add)?;
    be.dump("text.refined", &text)?;

    let score_rgb = score_map(be, c, &r.tokens, &text)?;
    let score_sne = score_map(be, c, &s.tokens, &text)?;
    be.dump("score.rgb", &score_rgb)?;
    be.dump("score.sne", &score_sne)?;
    let t = ot_fusion::project_text(be, &text)?;
    let temperature = be.scalar("ot_score_prior_temperature")?;
    // Config::validate keeps OT levels within 1..=4; p1 has no normal counterpart.
    let p1 = pr.p1.expect("the RGB pyramid has p1");
    let mut levels = [p1, pr.p2, pr.p3, pr.p4];
    let sne_levels = [None, Some(ps.p2), Some(ps.p3), Some(ps.p4)];
    for &l in &c.ot.levels {
        let Some(sne) = &sne_levels[l - 1] else {
            return Err(crate::error::Error::Config(format!(
                "OT level {l} has no normal-branch feature"
            )));
        };
        levels[l - 1] = ot_fusion::fuse_level(
            be,
            c,
            l,
            &levels[l - 1],
            sne,
            (&score_rgb, &score_sne),
            &t,
            temperature,
        )?;
    }
    Ok(Encoded { levels, text })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::cpu::CpuBackend;
    use crate::model::gpu::GpuBackend;
    use crate::model::weights::Weights;
    use crate::tensor::DType;
    use crate::testing::{assert_close, gpu, seed, Rng};

    /// Names whose values are probabilities: compared in absolute terms. Transport plans
    /// are compared as features: a plan entry moves by about plan (1 - plan) dC / eps, so
    /// the f16 features' cost error (~1e-3) is amplified 20-fold at eps 0.05.
    fn is_probability(name: &str) -> bool {
        name.starts_with("sag.") && name != "sag.anchor" || name.ends_with(".nu")
    }

    /// Synthetic weights for `c` and one frame of random normalised inputs.
    fn frame(c: &Config, weight_seed: u64) -> (Weights, HostTensor, HostTensor) {
        let weights = Weights::synthetic(c, &specs(c), weight_seed);
        let mut rng = Rng::new(seed());
        let s = c.image_size;
        let rgb = rng.tensor(&[3, s, s], 1.0, DType::F16);
        let normal = rng.tensor(&[3, s, s], 0.3, DType::F16);
        (weights, rgb, normal)
    }

    /// Builds the GPU plan on `ctx`, poisons its memory, runs one frame and reads the dumps.
    fn gpu_frame(
        ctx: &crate::GpuContext,
        c: &Config,
        w: &Weights,
        rgb: &HostTensor,
        normal: &HostTensor,
    ) -> std::collections::BTreeMap<String, HostTensor> {
        let mut g = GpuBackend::new(ctx, w);
        forward(&mut g, c, rgb, normal).unwrap();
        let model = g.finish().unwrap();
        model.plan.poison(ctx);
        model.run(ctx).unwrap();
        model.read_dumps(ctx).unwrap()
    }

    /// Compares every dump of one frame; returns the worst feature rel-L2 and the worst
    /// probability max-abs.
    pub(crate) fn compare_dumps(
        got: &std::collections::BTreeMap<String, HostTensor>,
        want: &std::collections::BTreeMap<String, HostTensor>,
    ) -> (f64, f64) {
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        let (mut worst_rel, mut worst_abs) = (0f64, 0f64);
        for (name, w) in want {
            if is_probability(name) {
                // Issue 3: probabilities within 1e-3 absolute.
                worst_abs = worst_abs.max(assert_close(name, &got[name], w, 1.0, 1e-3).max_abs);
            } else {
                // Issue 3: features within rel-L2 5e-3.
                worst_rel =
                    worst_rel.max(assert_close(name, &got[name], w, 5e-3, f64::INFINITY).rel_l2);
            }
        }
        (worst_rel, worst_abs)
    }

    #[test]
    fn running_the_encoder_again_allocates_nothing() {
        // A context of its own, so that only this model's buffers are counted.
        let ctx = crate::GpuContext::new().unwrap();
        let c = Config::tiny();
        let (weights, rgb, normal) = frame(&c, 5);
        let mut g = GpuBackend::new(&ctx, &weights);
        forward(&mut g, &c, &rgb, &normal).unwrap();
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

    #[test]
    fn tiny_encoder_gpu_plan_matches_cpu_reference_for_every_dump() {
        let c = Config::tiny();
        let (weights, rgb, normal) = frame(&c, 3);
        let mut cpu = CpuBackend::new(&weights);
        forward(&mut cpu, &c, &rgb, &normal).unwrap();
        compare_dumps(&gpu_frame(gpu(), &c, &weights, &rgb, &normal), &cpu.dumps);
    }

    #[test]
    #[ignore = "about 16 minutes here (GPU plan on lavapipe 12, CPU reference 3.5): \
                too slow for CI until the lavapipe kernels and the CPU reference are faster; \
                run with `cargo test --release -- --ignored real_size`"]
    fn real_size_encoder_one_frame_gpu_plan_matches_cpu_reference() {
        // eva02_b16_512 with synthetic weights: one frame per executor.
        let c = Config::eva02_b16_512();
        let (weights, rgb, normal) = frame(&c, 7);
        let t0 = std::time::Instant::now();
        let got = gpu_frame(gpu(), &c, &weights, &rgb, &normal);
        let t_gpu = t0.elapsed();
        let mut cpu = CpuBackend::new(&weights);
        forward(&mut cpu, &c, &rgb, &normal).unwrap();
        eprintln!(
            "GPU frame (with build) {t_gpu:.1?}, CPU reference {:.1?}",
            t0.elapsed() - t_gpu
        );
        let (rel, abs) = compare_dumps(&got, &cpu.dumps);
        eprintln!("worst feature rel-L2 {rel:.2e}, worst probability max-abs {abs:.2e}");
    }
}
