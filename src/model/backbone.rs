//! EVA02-CLIP-B/16 (one instance for RGB, one for normals): patch embedding, CLS and
//! position embeddings, pre-norm blocks with 2-D RoPE on patch tokens, sub-LN attention
//! (`inner_attn_ln`) and SwiGLU MLP (`ffn_ln`), then `norm` and `head` on every token.
//!
//! - input: [3, S, S] normalised image. Tokens: [1 + G*G, width], CLS first, G = S / 16.
//! - outputs: `cls` [1, embed], `tokens` [G*G, embed], and `feature`, the patch tokens of
//!   block `feature_block` before any norm, [G*G, width], which feeds the pyramid.

use super::backend::{After, Backend, ConvSpec, Roped};
use super::layers::{normed_linear, normed_linears_to, Bias, Norm};
use super::precision;
use super::weights::{linear_specs, norm_specs, Init, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::rope::eva02_tables;
use crate::tensor::DType;

/// What a backbone hands on.
pub struct BackboneOut<T> {
    pub cls: T,
    pub tokens: T,
    /// CLS then the tokens, [1 + G*G, E]: the memory the context decoder reads (`cls`
    /// and `tokens` are its rows).
    pub all: T,
    pub feature: T,
}

/// The weights of the backbone under `prefix` (`backbone` or `sne_backbone`).
pub fn specs(c: &Config, prefix: &str) -> Vec<Spec> {
    let b = &c.backbone;
    let (w, p, t) = (b.width, c.patch_size, c.grid() * c.grid() + 1);
    let mut s = vec![
        Spec::new(
            format!("{prefix}.patch_embed.proj.weight"),
            &[w, 3, p, p],
            Init::Normal(1.0 / ((3 * p * p) as f32).sqrt()),
        ),
        Spec::new(
            format!("{prefix}.patch_embed.proj.bias"),
            &[w],
            Init::Normal(0.02),
        ),
        Spec::new(format!("{prefix}.cls_token"), &[1, w], Init::Normal(0.02)),
        Spec::new(format!("{prefix}.pos_embed"), &[t, w], Init::Normal(0.02)),
    ];
    for i in 0..b.depth {
        let blk = format!("{prefix}.blocks.{i}");
        norm_specs(&mut s, &format!("{blk}.norm1"), w);
        linear_specs(&mut s, &format!("{blk}.attn.q_proj"), w, w, false);
        s.push(Spec::new(
            format!("{blk}.attn.q_bias"),
            &[w],
            Init::Normal(0.02),
        ));
        linear_specs(&mut s, &format!("{blk}.attn.k_proj"), w, w, false);
        linear_specs(&mut s, &format!("{blk}.attn.v_proj"), w, w, false);
        s.push(Spec::new(
            format!("{blk}.attn.v_bias"),
            &[w],
            Init::Normal(0.02),
        ));
        norm_specs(&mut s, &format!("{blk}.attn.inner_attn_ln"), w);
        linear_specs(&mut s, &format!("{blk}.attn.proj"), w, w, true);
        norm_specs(&mut s, &format!("{blk}.norm2"), w);
        linear_specs(&mut s, &format!("{blk}.mlp.w1"), w, b.mlp_hidden, true);
        linear_specs(&mut s, &format!("{blk}.mlp.w2"), w, b.mlp_hidden, true);
        norm_specs(&mut s, &format!("{blk}.mlp.ffn_ln"), b.mlp_hidden);
        linear_specs(&mut s, &format!("{blk}.mlp.w3"), b.mlp_hidden, w, true);
    }
    norm_specs(&mut s, &format!("{prefix}.norm"), w);
    linear_specs(&mut s, &format!("{prefix}.head"), w, b.embed_dim, true);
    s
}

/// The N outputs of a call that makes one per input given (linears, ropes).
fn array<T, const N: usize>(v: Vec<T>) -> [T; N] {
    v.try_into()
        .unwrap_or_else(|_| unreachable!("one output per input"))
}

/// One pre-norm block: x + proj(inner_ln(attn(rope(q), rope(k), v))), then
/// x + w3(ffn_ln(silu(w1 h) * w2 h)).
fn block<B: Backend>(
    be: &mut B,
    c: &Config,
    x: &B::T,
    blk: &str,
    rope: &(B::T, B::T),
) -> Result<B::T> {
    let (b, eps) = (&c.backbone, c.backbone.ln_eps);
    // The stream x may be f32 (Precision::residual) and the branch intermediates too
    // (Precision::branches); the GEMMs read f16 from the norms either way.
    let inner = be.precision().branches.then_some(DType::F32);
    let gin = Some(precision::dtype(be.precision().gemm_in));
    let (n1, n2) = (format!("{blk}.norm1"), format!("{blk}.norm2"));
    let (inner_ln, ffn_ln) = (
        format!("{blk}.attn.inner_attn_ln"),
        format!("{blk}.mlp.ffn_ln"),
    );
    // Each norm feeds one GEMM only, which normalises as it reads (Backend::normed_linears).
    let norm = |name| Norm {
        out: gin,
        ..Norm::named(name, eps)
    };
    let attn = |p: &str| format!("{blk}.attn.{p}");
    let (qb, vb) = (attn("q_bias"), attn("v_bias"));
    // q and k rotated from token 1 on (CLS is not).
    let roped = Roped {
        planes: 2,
        cos: &rope.0,
        sin: &rope.1,
        heads: b.heads,
        start: 1,
    };
    let qkv = normed_linears_to(
        be,
        x,
        norm(&n1),
        &[
            (&attn("q_proj"), Bias::Named(&qb)),
            (&attn("k_proj"), Bias::None),
            (&attn("v_proj"), Bias::Named(&vb)),
        ],
        After::Roped(roped),
        inner,
    )?;
    let [q, k, v] = array(qkv);
    let a = be.attention(&q, &k, &v, b.heads, (c.head_dim() as f32).powf(-0.5), None)?;
    let proj = attn("proj");
    let none = Activation::None;
    let x = normed_linear(be, &a, norm(&inner_ln), (&proj, Bias::Own), none, Some(x))?;
    let (w1, w2) = (format!("{blk}.mlp.w1"), format!("{blk}.mlp.w2"));
    let layers = [(&w1[..], Bias::Own), (&w2[..], Bias::Own)];
    let gates = normed_linears_to(be, &x, norm(&n2), &layers, After::Linears, inner)?;
    let [g1, g2] = array(gates);
    let w3 = format!("{blk}.mlp.w3");
    let ffn = Norm {
        gate: Some(&g2),
        ..norm(&ffn_ln)
    };
    normed_linear(be, &g1, ffn, (&w3, Bias::Own), none, Some(&x))
}

/// Runs the backbone under `prefix` on `image` and dumps `{branch}.cls`,
/// `{branch}.tokens` and `{branch}.block{feature_block}`.
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    prefix: &str,
    branch: &str,
    image: &B::T,
) -> Result<BackboneOut<B::T>> {
    let b = &c.backbone;
    let n = c.grid() * c.grid();
    let w = be.weight(&format!("{prefix}.patch_embed.proj.weight"))?;
    let bias = be.weight(&format!("{prefix}.patch_embed.proj.bias"))?;
    let spec = ConvSpec {
        stride: c.patch_size,
        pad: 0,
        act: Activation::None,
        out_tokens: true,
        out: None,
    };
    let patches = be.conv2d(image, &w, Some(&bias), spec)?;
    let cls = be.weight(&format!("{prefix}.cls_token"))?;
    let pos = be.weight(&format!("{prefix}.pos_embed"))?;
    let stream = precision::dtype(be.precision().residual);
    let mut x = be.tokens(&cls, &patches, &pos, stream)?;
    let (cos, sin) = eva02_tables(c.grid(), c.head_dim(), b.rope_pt_seq_len, b.rope_theta)?;
    let rope = (
        be.constant("rope.cos", &cos, DType::F32)?,
        be.constant("rope.sin", &sin, DType::F32)?,
    );
    let mut feature = None;
    for i in 0..b.depth {
        x = block(be, c, &x, &format!("{prefix}.blocks.{i}"), &rope)?;
        if i == b.feature_block {
            let f = be.slice_rows(&x, 1, n)?;
            let f = be.cast(&f, DType::F16)?; // the pyramid's f16 input
            be.dump(&format!("{branch}.block{i}"), &f)?;
            feature = Some(f);
        }
    }
    // `norm` (f16 out where it is written) feeds `head` alone.
    let (norm, head) = (format!("{prefix}.norm"), format!("{prefix}.head"));
    let n16 = Norm {
        out: Some(DType::F16),
        ..Norm::named(&norm, b.ln_eps)
    };
    let x = normed_linear(be, &x, n16, (&head, Bias::Own), Activation::None, None)?;
    let cls = be.slice_rows(&x, 0, 1)?;
    let tokens = be.slice_rows(&x, 1, n)?;
    be.dump_as(&format!("{branch}.cls"), &cls, &[b.embed_dim])?;
    be.dump(&format!("{branch}.tokens"), &tokens)?;
    // Config::validate guarantees feature_block < depth, so the loop set it.
    Ok(BackboneOut {
        cls,
        tokens,
        all: x,
        feature: feature.expect("feature_block < depth"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::cpu::CpuBackend;
    use crate::model::gpu::GpuBackend;
    use crate::model::weights::Weights;
    use crate::tensor::{DType, HostTensor};
    use crate::testing::{assert_close, gpu, seed, Rng};

    #[test]
    fn tiny_backbone_gpu_plan_matches_cpu_reference() {
        let c = Config::tiny();
        let weights = Weights::synthetic(&c, &specs(&c, "backbone"), 11);
        let mut rng = Rng::new(seed());
        let s = c.image_size;
        let image = rng.tensor(&[3, s, s], 1.0, DType::F16);
        let mut cpu = CpuBackend::new(&weights);
        let x = cpu.input("rgb", &image, DType::F16).unwrap();
        forward(&mut cpu, &c, "backbone", "rgb", &x).unwrap();
        let mut g = GpuBackend::new(gpu(), &weights);
        let x = g.input("rgb", &image, DType::F16).unwrap();
        forward(&mut g, &c, "backbone", "rgb", &x).unwrap();
        let model = g.finish().unwrap();
        model.plan.poison(gpu());
        model.run(gpu()).unwrap();
        let got = model.read_dumps(gpu()).unwrap();
        let want: std::collections::BTreeMap<String, HostTensor> = cpu.dumps;
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        for (name, w) in &want {
            // Issue 3: features within rel-L2 5e-3 (f16 activations through 4 blocks).
            assert_close(name, &got[name], w, 5e-3, 5e-2);
        }
    }
}
