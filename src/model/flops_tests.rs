//! The FLOPs of one frame counted independently, in closed form from the [`Config`] alone:
//! the count that the GPU plan's FLOP counter (`Plan::flops`, credited per dispatch by
//! `PlanBuilder::count_flops`) is tested against. Nothing here calls the model code, the
//! weight specs, a backend or a plan; every shape is written out again from the config, so
//! that a wrong shape or a missed or doubled call on either side shows up as a mismatch.
//!
//! Conventions (2 FLOPs per multiply-add), those of the counter:
//! - Linear on M rows with weight [N, K] (`Backend::linear`): 2 M N K (bias, activation
//!   and residual not counted);
//! - `Backend::matmul` a [M, K] @ b [K, N]: 2 M N K;
//! - conv2d: 2 Cout Ho Wo (Cin / groups) kh kw (every conv here has groups = 1);
//! - transposed conv, kernel = stride s: 2 Cin Cout s s H W (input H, W);
//! - `Backend::attention` q [Nq, D], k, v [Nk, D]: 4 Nq Nk D (q . k and p . v over all
//!   heads; hidden keys counted as well);
//! - nothing else: cosine, softmax, sinkhorn, barycentric, soft_union, seg_map, the
//!   sampling of deformable attention (the Linear layers around it are counted), norms,
//!   resize, RoPE, elementwise ops, D2NT and preprocessing are 0.
//!
//! The count does not depend on the camera frame: preprocessing resizes both inputs to
//! `image_size` (frame.rs) and only the final resize (stage `output`, network.rs) and D2NT
//! (stage `d2nt`) see the frame size, and neither is counted. The stages `preprocess`,
//! `d2nt` and `output` therefore count 0 and have no term.
//!
//! Each term is named `stage/what`, the stage being the one the model code sets with
//! `Backend::stage` (encoder.rs, network.rs) around the call, the same `stage/` prefix the
//! plan's dispatch labels carry (`gpu::plan::stage_of`), so per-stage sums compare.

use crate::config::Config;

/// `Backend::linear` of M rows with a weight [N, K], or `matmul` [M, K] @ [K, N].
fn gemm(m: u64, n: u64, k: u64) -> u64 {
    2 * m * n * k
}

/// `Backend::attention` with q [nq, d], k and v [nk, d].
fn attn(nq: u64, nk: u64, d: u64) -> u64 {
    4 * nq * nk * d
}

/// conv2d of a [cin, ., .] map into [cout, ho, wo] with a k x k kernel, groups = 1.
fn conv(cout: u64, ho: u64, wo: u64, cin: u64, k: u64) -> u64 {
    2 * cout * ho * wo * cin * k * k
}

/// Transposed conv (kernel = stride s) of a [cin, h, w] map into cout channels.
fn conv_t(cin: u64, cout: u64, s: u64, h: u64, w: u64) -> u64 {
    2 * cin * cout * s * s * h * w
}

/// Output side of a convolution: (n + 2 pad - k) / stride + 1.
fn conv_out(n: u64, k: u64, stride: u64, pad: u64) -> u64 {
    (n + 2 * pad - k) / stride + 1
}

/// The dimensions every term reads, as u64.
struct Dims {
    /// Token grid side G = image_size / patch_size.
    g: u64,
    /// Backbone rows: CLS + G*G patch tokens.
    t: u64,
    /// Patch size P.
    p: u64,
    /// Backbone width, depth, SwiGLU hidden, embed (CLIP) dim.
    bw: u64,
    depth: u64,
    bh: u64,
    e: u64,
    /// Text anchors = queries of the mask decoder.
    a: u64,
    /// Context decoder width, layers, MLP hidden.
    cw: u64,
    cl: u64,
    ch: u64,
    /// Decode head width, FFN hidden, heads, points, pixel layers, decoder layers.
    dw: u64,
    dff: u64,
    dheads: u64,
    points: u64,
    pl: u64,
    dl: u64,
    /// Tokens of the deformable levels p4, p3, p2 (`pixel_decoder::level_sizes`):
    /// (G/2)^2, G^2, (2G)^2, and their sum.
    lv: [u64; 3],
    q: u64,
    /// Pixels of p1, the mask features' map: (4G)^2.
    p1: u64,
}

impl Dims {
    fn new(c: &Config) -> Self {
        let u = |x: usize| x as u64;
        let g = u(c.grid());
        let lv = [(g / 2) * (g / 2), g * g, (2 * g) * (2 * g)];
        Dims {
            g,
            t: g * g + 1,
            p: u(c.patch_size),
            bw: u(c.backbone.width),
            depth: u(c.backbone.depth),
            bh: u(c.backbone.mlp_hidden),
            e: u(c.backbone.embed_dim),
            a: u(c.scene.anchors),
            cw: u(c.context.width),
            cl: u(c.context.layers),
            ch: u(c.context.mlp_hidden),
            dw: u(c.decode.width),
            dff: u(c.decode.ffn_hidden),
            dheads: u(c.decode.heads),
            points: u(c.decode.points),
            pl: u(c.decode.pixel_layers),
            dl: u(c.decode.decoder_layers),
            lv,
            q: lv.iter().sum(),
            p1: (4 * g) * (4 * g),
        }
    }
}

/// backbone.rs `forward` and `block`, T = G*G + 1 rows (CLS included) throughout.
macro_rules! backbone_terms {
    ($stage:literal, $d:expr) => {{
        let d = $d;
        let (t, w, h) = (d.t, d.bw, d.bh);
        vec![
            // forward: patch_embed.proj conv2d [3, S, S] -> [W, G, G], kernel = stride = P.
            (concat!($stage, "/patch_embed"), conv(w, d.g, d.g, 3, d.p)),
            // block: attn.{q,k,v}_proj, Linear [W, W] on T rows, x depth.
            (
                concat!($stage, "/attn.qkv_proj"),
                d.depth * 3 * gemm(t, w, w),
            ),
            // block: attention(q, k, v) [T, W] each (all T rows; RoPE only on patches).
            (concat!($stage, "/attention"), d.depth * attn(t, t, w)),
            // block: attn.proj, Linear [W, W] on T rows.
            (concat!($stage, "/attn.proj"), d.depth * gemm(t, w, w)),
            // block: mlp.w1 and mlp.w2 (SwiGLU gate and value), Linear [H, W] on T rows.
            (concat!($stage, "/mlp.w1_w2"), d.depth * 2 * gemm(t, h, w)),
            // block: mlp.w3, Linear [W, H] on T rows.
            (concat!($stage, "/mlp.w3"), d.depth * gemm(t, w, h)),
            // forward: head, Linear [E, W] on all T rows after `norm`.
            (concat!($stage, "/head"), gemm(t, d.e, w)),
        ]
    }};
}

/// context_decoder.rs `forward` and `attend` under one prefix: text A = anchors rows,
/// memory = [CLS; tokens] of the backbone, T = G*G + 1 rows of E.
macro_rules! context_terms {
    ($name:literal, $d:expr) => {{
        let d = $d;
        let (a, t, w) = (d.a, d.t, d.cw);
        vec![
            // memory_proj.1, Linear [Cw, E] on the T visual rows.
            (
                concat!("scene+context/", $name, ".memory_proj"),
                gemm(t, w, d.e),
            ),
            // text_proj.1, Linear [Cw, E] on the A anchor rows.
            (
                concat!("scene+context/", $name, ".text_proj"),
                gemm(a, w, d.e),
            ),
            // per layer, self_attn: q, k, v [Cw, Cw] and proj [Cw, Cw], all on A rows.
            (
                concat!("scene+context/", $name, ".self_attn.qkv_out_proj"),
                d.cl * 4 * gemm(a, w, w),
            ),
            // per layer, self_attn: attention A x A, width Cw.
            (
                concat!("scene+context/", $name, ".self_attn.attention"),
                d.cl * attn(a, a, w),
            ),
            // per layer, cross_attn: q_proj and proj on A rows.
            (
                concat!("scene+context/", $name, ".cross_attn.q_out_proj"),
                d.cl * 2 * gemm(a, w, w),
            ),
            // per layer, cross_attn: k_proj and v_proj [Cw, Cw] on the T memory rows.
            (
                concat!("scene+context/", $name, ".cross_attn.kv_proj"),
                d.cl * 2 * gemm(t, w, w),
            ),
            // per layer, cross_attn: attention A x T, width Cw.
            (
                concat!("scene+context/", $name, ".cross_attn.attention"),
                d.cl * attn(a, t, w),
            ),
            // per layer, mlp.0 [Ch, Cw] and mlp.3 [Cw, Ch] on A rows.
            (
                concat!("scene+context/", $name, ".mlp"),
                d.cl * 2 * gemm(a, d.ch, w),
            ),
            // out_proj.1, Linear [E, Cw] on A rows.
            (
                concat!("scene+context/", $name, ".out_proj"),
                gemm(a, d.e, w),
            ),
        ]
    }};
}

/// The named terms, `stage/what`, in the order the network runs them.
pub(crate) fn flops_terms(c: &Config) -> Vec<(&'static str, u64)> {
    let d = Dims::new(c);
    let mut v: Vec<(&'static str, u64)> = Vec::new();

    // Stages backbone.rgb and backbone.sne (encoder.rs): two backbones of one shape.
    v.extend(backbone_terms!("backbone.rgb", &d));
    v.extend(backbone_terms!("backbone.sne", &d));

    // Stage pyramid (pyramid.rs `forward`), p3 = feature [W, G, G].
    let (w, g) = (d.bw, d.g);
    let g4 = conv_out(g, 3, 2, 1); // p4 side: 3x3, stride 2, pad 1 (G / 2 for an even G)
    v.extend([
        // patch_expand1 ConvTranspose s2 [W, W, 2, 2], p3 (G x G) -> p2, both branches.
        ("pyramid/patch_expand1", 2 * conv_t(w, w, 2, g, g)),
        // patch_expand2 on p2 (2G x 2G) -> p1, RGB branch only (`with_p1`).
        ("pyramid/patch_expand2", conv_t(w, w, 2, 2 * g, 2 * g)),
        // patch_merge1 conv 3x3 s2 p1 [W, W, 3, 3], p3 -> p4, both branches.
        ("pyramid/patch_merge1", 2 * conv(w, g4, g4, w, 3)),
    ]);

    // Stage scene+context: scene_anchor.rs `forward`, then the two context decoders.
    let sc = &c.scene;
    let (nw, nl, nr) = (
        sc.weather.len() as u64,
        sc.light.len() as u64,
        sc.road.len() as u64,
    );
    v.extend([
        // `outer`: Linear of x [a, 1] with weight [b, 1], once for weather x light and once
        // for (weather x light) x road: 2 a b.
        (
            "scene+context/sag.outer",
            gemm(nw, nl, 1) + gemm(nw * nl, nr, 1),
        ),
        // joint [1, scenes] @ cached_prototypes [scenes, anchors * E] (matmul).
        (
            "scene+context/sag.prototypes",
            gemm(1, d.a * d.e, nw * nl * nr),
        ),
    ]);
    v.extend(context_terms!("context_decoder", &d));
    v.extend(context_terms!("context_decoder_sne", &d));

    // Stage ot_fusion (encoder.rs, ot_fusion.rs): score maps, Sinkhorn and barycentric
    // projections count 0; only `project_text`, text_proj [W, E] on A rows.
    v.push(("ot_fusion/text_proj", gemm(d.a, w, d.e)));

    // Stage pixel_decoder (pixel_decoder.rs `forward`), Dw = decode width, Q = sum of the
    // deformable levels' tokens (p4, p3, p2), samples = 3 levels x points x heads.
    let (dw, q, a) = (d.dw, d.q, d.a);
    let samples = 3 * d.points * d.dheads;
    v.extend([
        // input_convs.{0,1,2}.conv 1x1 [Dw, W, 1, 1] on the fused p4, p3, p2 (W channels):
        // 2 Dw W times the level's tokens, summed.
        (
            "pixel_decoder/input_convs",
            d.lv.iter().map(|&n| conv(dw, n, 1, w, 1)).sum::<u64>(), // Ho Wo = n as n x 1
        ),
        // text_proj, Linear [Dw, E] on A rows.
        ("pixel_decoder/text_proj", gemm(a, dw, d.e)),
        // per layer, attentions.0 (MSDeformAttn): value_proj and output_proj [Dw, Dw] on Q.
        (
            "pixel_decoder/deform.value_output_proj",
            d.pl * 2 * gemm(q, dw, dw),
        ),
        // per layer: sampling_offsets [2 samples, Dw] on Q.
        (
            "pixel_decoder/deform.sampling_offsets",
            d.pl * gemm(q, 2 * samples, dw),
        ),
        // per layer: attention_weights [samples, Dw] on Q.
        (
            "pixel_decoder/deform.attention_weights",
            d.pl * gemm(q, samples, dw),
        ),
        // per layer, attentions.1 (mha to the text): q_proj and out_proj [Dw, Dw] on Q.
        (
            "pixel_decoder/text_attn.q_out_proj",
            d.pl * 2 * gemm(q, dw, dw),
        ),
        // per layer: k_proj and v_proj [Dw, Dw] on the A text rows.
        (
            "pixel_decoder/text_attn.kv_proj",
            d.pl * 2 * gemm(a, dw, dw),
        ),
        // per layer: attention Q x A, width Dw.
        ("pixel_decoder/text_attn.attention", d.pl * attn(q, a, dw)),
        // per layer, ffns.0: layers.0.0 [Dff, Dw] and layers.1 [Dw, Dff] on Q.
        ("pixel_decoder/ffn", d.pl * 2 * gemm(q, d.dff, dw)),
        // lateral_convs.0.conv 1x1 [Dw, W] on p1 (4G x 4G).
        ("pixel_decoder/lateral_conv", conv(dw, d.p1, 1, w, 1)),
        // output_convs.0.conv 3x3 pad 1 [Dw, Dw] on p1.
        ("pixel_decoder/output_conv", conv(dw, d.p1, 1, dw, 3)),
        // mask_feature conv 1x1 [Dw, Dw] on p1.
        ("pixel_decoder/mask_feature", conv(dw, d.p1, 1, dw, 1)),
    ]);

    // Stage mask_decoder (mask_decoder.rs `forward` and `predict`): A queries, one
    // prediction before the layers and one after each (decoder_layers + 1); layer i
    // cross-attends to level i % 3 (p4, p3, p2 tokens).
    let preds = d.dl + 1;
    let classes = c.class_names.len() as u64 + 1;
    let cross_keys: u64 = (0..d.dl).map(|i| d.lv[(i % 3) as usize]).sum();
    v.extend([
        // text_proj.0 [Dw, E] and text_proj.2 [Dw, Dw] on A rows.
        ("mask_decoder/text_proj", gemm(a, dw, d.e) + gemm(a, dw, dw)),
        // per layer, attentions.0 (masked cross): q_proj and out_proj [Dw, Dw] on A rows.
        (
            "mask_decoder/cross_attn.q_out_proj",
            d.dl * 2 * gemm(a, dw, dw),
        ),
        // per layer: k_proj and v_proj [Dw, Dw] on the H_l W_l rows of level i % 3.
        (
            "mask_decoder/cross_attn.kv_proj",
            2 * gemm(cross_keys, dw, dw),
        ),
        // per layer: attention A x H_l W_l, width Dw (hidden keys counted).
        ("mask_decoder/cross_attn.attention", attn(a, cross_keys, dw)),
        // per layer, attentions.1 (self): q, k, v and out_proj [Dw, Dw] on A rows.
        (
            "mask_decoder/self_attn.qkv_out_proj",
            d.dl * 4 * gemm(a, dw, dw),
        ),
        // per layer: attention A x A, width Dw.
        ("mask_decoder/self_attn.attention", d.dl * attn(a, a, dw)),
        // per layer, ffns.0: [Dff, Dw] and [Dw, Dff] on A rows.
        ("mask_decoder/ffn", d.dl * 2 * gemm(a, d.dff, dw)),
        // per prediction: cls_embed [classes + 1, Dw] on A rows.
        ("mask_decoder/cls_embed", preds * gemm(a, classes, dw)),
        // per prediction: mask_embed.{0,2,4} [Dw, Dw] on A rows.
        ("mask_decoder/mask_embed", preds * 3 * gemm(a, dw, dw)),
        // per prediction: mask logits, m [A, Dw] @ mask_features [Dw, (4G)^2] (matmul).
        ("mask_decoder/mask_product", preds * gemm(a, d.p1, dw)),
    ]);
    v
}

/// FLOPs of one frame counted in closed form from the config alone: the sum of
/// [`flops_terms`]; independent of the camera frame's size.
pub(crate) fn flops_from_config(c: &Config) -> u64 {
    flops_terms(c).iter().map(|&(_, f)| f).sum()
}

/// FLOPs of `(stage/what, flops)` items summed per stage (`gpu::stage_of`): the terms
/// here and the plan's dispatches alike.
pub(crate) fn per_stage<'a>(
    items: impl IntoIterator<Item = (&'a str, u64)>,
) -> std::collections::BTreeMap<&'a str, u64> {
    let mut out = std::collections::BTreeMap::new();
    for (name, f) in items {
        *out.entry(crate::gpu::stage_of(name)).or_default() += f;
    }
    out
}

/// [`flops_terms`] summed per stage.
pub(crate) fn flops_by_stage(c: &Config) -> std::collections::BTreeMap<&'static str, u64> {
    per_stage(flops_terms(c))
}
