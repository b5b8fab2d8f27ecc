//! DenseCLIP's ContextDecoder, one for RGB (`context_decoder`) and one for normals
//! (`context_decoder_sne`): the text attends to the image's [CLS; tokens] embeddings.
//!
//! ```text
//! mem = LN(Linear(LN(visual)))           memory_proj
//! x   = Linear(LN(text))                 text_proj
//! per layer:  x += proj(self_attn(LN1(x)))
//!             x += proj(cross_attn(LN2(x), mem, mem))
//!             x += mlp(LN3(x))            Linear, GELU, Linear
//! out = Linear(LN(x))                     out_proj
//! ```
//! Attention: q/k/v projections without bias, `proj` with bias, scale head_dim^-0.5.
//! - `text`: [anchors, E] f32. `visual`: [1 + G*G, E]. Output: [anchors, E] f32.

use super::backend::Backend;
use super::layers::{
    kv_projections, linear_mlp, linear_normed, norm, normed_cross_attention, normed_linear,
    self_attention, Around, Bias, Norm,
};
use super::weights::{linear_specs, norm_specs, Spec};
use crate::config::Config;
use crate::error::Result;
use crate::ops::activation::Activation;
use crate::tensor::DType;

/// The weights of the decoder under `prefix`.
pub fn specs(c: &Config, prefix: &str) -> Vec<Spec> {
    let (e, cd) = (c.backbone.embed_dim, &c.context);
    let w = cd.width;
    let mut s = Vec::new();
    norm_specs(&mut s, &format!("{prefix}.memory_proj.0"), e);
    linear_specs(&mut s, &format!("{prefix}.memory_proj.1"), e, w, true);
    norm_specs(&mut s, &format!("{prefix}.memory_proj.2"), w);
    norm_specs(&mut s, &format!("{prefix}.text_proj.0"), e);
    linear_specs(&mut s, &format!("{prefix}.text_proj.1"), e, w, true);
    for i in 0..cd.layers {
        let l = format!("{prefix}.decoder.{i}");
        for attn in ["self_attn", "cross_attn"] {
            for p in ["q_proj", "k_proj", "v_proj"] {
                linear_specs(&mut s, &format!("{l}.{attn}.{p}"), w, w, false);
            }
            linear_specs(&mut s, &format!("{l}.{attn}.proj"), w, w, true);
        }
        for n in ["norm1", "norm2", "norm3"] {
            norm_specs(&mut s, &format!("{l}.{n}"), w);
        }
        linear_specs(&mut s, &format!("{l}.mlp.0"), w, cd.mlp_hidden, true);
        linear_specs(&mut s, &format!("{l}.mlp.3"), cd.mlp_hidden, w, true);
    }
    norm_specs(&mut s, &format!("{prefix}.out_proj.0"), w);
    linear_specs(&mut s, &format!("{prefix}.out_proj.1"), w, e, true);
    s
}

/// Runs the decoder under `prefix`: the text update CD(text, visual).
pub fn forward<B: Backend>(
    be: &mut B,
    c: &Config,
    prefix: &str,
    text: &B::T,
    visual: &B::T,
) -> Result<B::T> {
    let (cd, eps) = (&c.context, c.context.ln_eps);
    let none = Activation::None;
    let (m0, t0, o0) = (
        format!("{prefix}.memory_proj.0"),
        format!("{prefix}.text_proj.0"),
        format!("{prefix}.out_proj.0"),
    );
    let (m1, t1, o1) = (
        format!("{prefix}.memory_proj.1"),
        format!("{prefix}.text_proj.1"),
        format!("{prefix}.out_proj.1"),
    );
    // memory_proj: LN, Linear, LN. The first norm's rows are the backbone's 1025 tokens,
    // too many for the GEMM to normalise as it reads them (matmul::norm_pays), so it runs
    // first; the Linear and the last norm are one dispatch where the plan can
    // (Backend::linear_normed).
    let v = norm(be, visual, &m0, eps)?;
    let m2 = format!("{prefix}.memory_proj.2");
    let m = linear_normed(be, &v, (&m1, Bias::Own), none, None, (&m2, eps))?;
    let mut x = normed_linear(
        be,
        text,
        Norm::named(&t0, eps),
        (&t1, Bias::Own),
        none,
        None,
    )?;
    let layer = |i: usize| format!("{prefix}.decoder.{i}");
    // Every layer's cross-attention keys and values at once: they all read the memory, in
    // f32 as the text side runs.
    let names: Vec<String> = (0..c.context.layers)
        .map(|i| format!("{}.cross_attn", layer(i)))
        .collect();
    let mem_kv = kv_projections(be, &names, Bias::None, (&m, Some(DType::F32)), None)?;
    for (i, (mk, mv)) in mem_kv.iter().enumerate() {
        let l = layer(i);
        let (n1, n2, n3) = (
            format!("{l}.norm1"),
            format!("{l}.norm2"),
            format!("{l}.norm3"),
        );
        let sa = format!("{l}.self_attn");
        let around = Around {
            pre: None,
            norm_in: Some(Norm::named(&n1, eps)),
            pos: None,
            norm_out: None,
            ffn: None,
        };
        x = self_attention(be, &x, (&sa, Bias::None, "proj"), cd.heads, around)?;
        // x + proj(cross_attn(LN2(x), mem, mem)), then that plus mlp(LN3(it)).
        let (q, proj) = (
            format!("{l}.cross_attn.q_proj"),
            format!("{l}.cross_attn.proj"),
        );
        let n = Norm::named(&n2, eps);
        let a = normed_cross_attention(be, (&q, Bias::None), &x, n, (mk, mv), cd.heads)?;
        let (fc, fc2) = (format!("{l}.mlp.0"), format!("{l}.mlp.3"));
        let layers = [
            (&fc[..], Bias::Own, Activation::Gelu),
            (&fc2[..], Bias::Own, none),
        ];
        let pre = (&proj[..], Bias::Own);
        x = linear_mlp(be, (&a, pre), &x, Some(Norm::named(&n3, eps)), &layers)?;
    }
    normed_linear(be, &x, Norm::named(&o0, eps), (&o1, Bias::Own), none, None)
}
