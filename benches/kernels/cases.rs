//! The other cases: the copy bandwidth first, then attention, the memory-bound kernels
//! and the fused pairs, each once.

use super::inputs::{input, mm, stream, weight};
use otdrive::gpu::{PlanBuilder, TensorId};
use otdrive::ops::activation::Activation;
use otdrive::ops::attention::{attention, Attention, Kernel};
use otdrive::ops::deform_attn::{deform_attn_with, reference_points, DeformAttn, Lanes};
use otdrive::ops::elementwise::{binary, Binary, Unary};
use otdrive::ops::gemm::{Epilogue, Variant};
use otdrive::ops::group_norm::group_norm;
use otdrive::ops::layer_norm::{layer_norm, layer_norm_with, swiglu_layer_norm};
use otdrive::ops::layout::{copy_of, reshape};
use otdrive::ops::mask_hide::mask_hide;
use otdrive::ops::matmul::{linear_planes, matmul, matmul_with_stats, Matmul, Prologue, RowNorm};
use otdrive::ops::resize::{resize, resize_to, Mode, ResizeOpt};
use otdrive::ops::softmax::{softmax, softmax_with};
use otdrive::ops::RowKernel;
use otdrive::testing::Rng;
use otdrive::DType::{self, F16};

/// One benchmark: a name, a shape description, work counts, and how to record it.
pub(crate) struct Case {
    pub(crate) name: &'static str,
    pub(crate) shape: &'static str,
    pub(crate) flops: f64,
    pub(crate) bytes: f64,
    pub(crate) build: fn(&mut PlanBuilder, &mut Rng) -> TensorId,
}

/// EVA02's `x + proj(a)` (f32 stream, tiled core) and then `w1, w2` of its norm, with the
/// norm from the projection's row partials (`partials`) or as its own dispatch (f32 out,
/// as `Precision::gemm_in` has it).
pub(crate) fn stream_then_norm(pb: &mut PlanBuilder, r: &mut Rng, partials: bool) -> TensorId {
    let v = Variant::tiled(pb.ctx());
    let (a, x) = (stream(pb, &[1025, 768]), stream(pb, &[1025, 768]));
    let (wp, w12, g) = (
        weight(pb, r, &[768, 768]),
        weight(pb, r, &[2, 2048, 768]),
        weight(pb, r, &[768]),
    );
    let opt = Matmul {
        epilogue: Epilogue {
            residual: Some(x),
            ..Default::default()
        },
        out: Some(DType::F32),
        ..mm(v)
    };
    let norm = |partials| {
        Prologue::Norm(RowNorm {
            gamma: g,
            beta: g,
            eps: 1e-6,
            gate: None,
            partials,
        })
    };
    let (h, prologue) = if partials {
        let (y, stats) = matmul_with_stats(pb, a, wp, &opt).unwrap();
        (y, norm(Some(stats)))
    } else {
        let y = matmul(pb, a, wp, &opt).unwrap();
        let h = layer_norm(pb, y, g, g, 1e-6, Some(DType::F32)).unwrap();
        (h, Prologue::None)
    };
    linear_planes(pb, h, prologue, w12, None, DType::F32, v, None).unwrap()[1]
}

/// The deformable attention cases' bytes: value, offsets, logits and output in f16, refs.
const DEFORM_BYTES: f64 = 5376.0 * (2.0 * (256.0 + 192.0 + 96.0 + 256.0) + 4.0 * 2.0);

/// The pixel decoder's deformable attention on `lanes` (see the cases).
fn pixel_decoder_deform(pb: &mut PlanBuilder, r: &mut Rng, lanes: Lanes) -> TensorId {
    let levels = vec![(16, 16), (32, 32), (64, 64)];
    let geometry = DeformAttn {
        heads: 8,
        points: 4,
        levels: levels.clone(),
    };
    let value = input(pb, &[5376, 256]);
    let offsets = r.tensor(&[5376, 192], 2.0, F16);
    let offsets = pb.constant("offsets", &offsets, F16);
    let logits = r.tensor(&[5376, 96], 1.0, F16);
    let logits = pb.constant("logits", &logits, F16);
    let refs = pb.constant("refs", &reference_points(&levels), DType::F32);
    deform_attn_with(pb, [value, offsets, logits, refs], &geometry, lanes).unwrap()
}

/// EVA02's self-attention: 1025 tokens, 12 heads of 64.
pub(crate) fn eva02_attention(pb: &mut PlanBuilder, kernel: Kernel) -> TensorId {
    let (q, k, v) = (
        input(pb, &[1025, 768]),
        input(pb, &[1025, 768]),
        input(pb, &[1025, 768]),
    );
    let opt = Attention {
        heads: 12,
        scale: 0.125,
        mask: None,
        kernel,
    };
    attention(pb, q, k, v, &opt).unwrap()
}

pub(crate) fn cases() -> Vec<Case> {
    let attn = |q: usize, k: usize, h: usize, d: usize| 4.0 * (q * k * h * d) as f64;
    vec![
        // First: the copy bandwidth the memory-bound kernels are set against, rows a
        // multiple of 4 so that it moves four elements an invocation (`layout::copy`'s
        // best); then the same copy with odd rows, one element an invocation.
        Case {
            name: "copy",
            shape: "12300x1024",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 12300.0 * 1024.0,
            build: |pb, _| {
                let x = input(pb, &[12300, 1024]);
                copy_of(pb, x).unwrap()
            },
        },
        Case {
            name: "copy odd",
            shape: "12300x1025",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 12300.0 * 1025.0,
            build: |pb, _| {
                let x = input(pb, &[12300, 1025]);
                copy_of(pb, x).unwrap()
            },
        },
        // EVA02's attention projection onto its f32 stream and then norm2 -> w1, w2, as the
        // plain path's plan runs them: the projection leaving its rows' partial statistics
        // and the norm in w1, w2's prologue, against the norm's own dispatch between them.
        Case {
            name: "stream norm partials",
            shape: "proj, ln @ 2x (768x2048)",
            flops: 2.0 * 1025.0 * 768.0 * (768.0 + 2.0 * 2048.0),
            bytes: 0.0,
            build: |pb, r| stream_then_norm(pb, r, true),
        },
        Case {
            name: "stream norm apart",
            shape: "proj, ln @ 2x (768x2048)",
            flops: 2.0 * 1025.0 * 768.0 * (768.0 + 2.0 * 2048.0),
            bytes: 0.0,
            build: |pb, r| stream_then_norm(pb, r, false),
        },
        Case {
            name: "attention rows",
            shape: "1025x1025, 12x64",
            flops: attn(1025, 1025, 12, 64),
            bytes: 0.0,
            build: |pb, _| eva02_attention(pb, Kernel::Rows),
        },
        Case {
            name: "attention tiled",
            shape: "1025x1025, 12x64",
            flops: attn(1025, 1025, 12, 64),
            bytes: 0.0,
            build: |pb, _| eva02_attention(pb, Kernel::Tiled),
        },
        Case {
            name: "attention tiled-bcast",
            shape: "1025x1025, 12x64",
            flops: attn(1025, 1025, 12, 64),
            bytes: 0.0,
            build: |pb, _| eva02_attention(pb, Kernel::TiledBroadcast),
        },
        // Auto: the cooperative kernel where the adapter has one, else tiled (rows on
        // Mesa 26 and later's llvmpipe).
        Case {
            name: "attention auto",
            shape: "1025x1025, 12x64",
            flops: attn(1025, 1025, 12, 64),
            bytes: 0.0,
            build: |pb, _| eva02_attention(pb, Kernel::Auto),
        },
        Case {
            name: "attention split",
            shape: "2x16384, 8x32",
            flops: attn(2, 16384, 8, 32),
            bytes: 2.0 * 2.0 * 16384.0 * 256.0,
            build: |pb, _| {
                let (q, k, v) = (
                    input(pb, &[2, 256]),
                    input(pb, &[16384, 256]),
                    input(pb, &[16384, 256]),
                );
                attention(
                    pb,
                    q,
                    k,
                    v,
                    &Attention {
                        heads: 8,
                        scale: 32f32.powf(-0.5),
                        mask: None,
                        kernel: Kernel::Split,
                    },
                )
                .unwrap()
            },
        },
        // Auto: the subgroup kernel where the adapter has subgroups.
        Case {
            name: "layer_norm auto",
            shape: "5376x256",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 5376.0 * 256.0,
            build: |pb, r| {
                let (x, g) = (input(pb, &[5376, 256]), weight(pb, r, &[256]));
                layer_norm(pb, x, g, g, 1e-5, None).unwrap()
            },
        },
        // EVA02's ffn_ln on w1 and w2: reads two tensors, writes one.
        Case {
            name: "swiglu layer_norm",
            shape: "1025x2048",
            flops: 0.0,
            bytes: 3.0 * 2.0 * 1025.0 * 2048.0,
            build: |pb, r| {
                let (x, gate) = (input(pb, &[1025, 2048]), input(pb, &[1025, 2048]));
                let g = weight(pb, r, &[2048]);
                swiglu_layer_norm(pb, x, gate, (g, g), 1e-6, None, RowKernel::Auto).unwrap()
            },
        },
        // The backbones' norm1 and norm2: the f32 residual stream into the GEMM's f16.
        Case {
            name: "layer_norm stream",
            shape: "1025x768 f32 -> f16",
            flops: 0.0,
            bytes: (4.0 + 2.0) * 1025.0 * 768.0,
            build: |pb, r| {
                let (x, g) = (stream(pb, &[1025, 768]), weight(pb, r, &[768]));
                layer_norm(pb, x, g, g, 1e-6, Some(F16)).unwrap()
            },
        },
        // ffn_ln with f32 branches (Precision::branches).
        Case {
            name: "swiglu layer_norm f32",
            shape: "1025x2048 f32 -> f16",
            flops: 0.0,
            bytes: (2.0 * 4.0 + 2.0) * 1025.0 * 2048.0,
            build: |pb, r| {
                let (x, gate) = (stream(pb, &[1025, 2048]), stream(pb, &[1025, 2048]));
                let g = weight(pb, r, &[2048]);
                swiglu_layer_norm(pb, x, gate, (g, g), 1e-6, Some(F16), RowKernel::Auto).unwrap()
            },
        },
        // The pixel decoder's: 5376 queries on 3 levels, 8 heads x 32, 4 points, offsets
        // of a few pixels around each query's own pixel. Bytes: every input and the
        // output once (the bilinear reads of value hit each row several times), on each
        // lane count.
        Case {
            name: "deform_attn",
            shape: "5376q, 8x32, 3 levels x 4",
            flops: 0.0,
            bytes: DEFORM_BYTES,
            build: |pb, r| pixel_decoder_deform(pb, r, Lanes::One),
        },
        Case {
            name: "deform_attn quads",
            shape: "5376q, 8x32, 3 levels x 4",
            flops: 0.0,
            bytes: DEFORM_BYTES,
            build: |pb, r| pixel_decoder_deform(pb, r, Lanes::Quads),
        },
        Case {
            name: "layer_norm workgroup",
            shape: "5376x256",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 5376.0 * 256.0,
            build: |pb, r| {
                let (x, g) = (input(pb, &[5376, 256]), weight(pb, r, &[256]));
                layer_norm_with(pb, x, g, g, 1e-5, None, RowKernel::Workgroup).unwrap()
            },
        },
        Case {
            name: "layer_norm auto",
            shape: "1025x768",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 1025.0 * 768.0,
            build: |pb, r| {
                let (x, g) = (input(pb, &[1025, 768]), weight(pb, r, &[768]));
                layer_norm(pb, x, g, g, 1e-6, None).unwrap()
            },
        },
        Case {
            name: "group_norm relu",
            shape: "256x128x128, G32",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 256.0 * 16384.0,
            build: |pb, r| {
                let (x, g) = (input(pb, &[256, 128, 128]), weight(pb, r, &[256]));
                group_norm(pb, x, g, g, 32, 1e-5, Activation::Relu).unwrap()
            },
        },
        Case {
            name: "softmax auto",
            shape: "12300x1025",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 12300.0 * 1025.0,
            build: |pb, _| {
                let x = input(pb, &[12300, 1025]);
                softmax(pb, x, 0.125, F16).unwrap()
            },
        },
        Case {
            name: "softmax workgroup",
            shape: "12300x1025",
            flops: 0.0,
            bytes: 2.0 * 2.0 * 12300.0 * 1025.0,
            build: |pb, _| {
                let x = input(pb, &[12300, 1025]);
                softmax_with(pb, x, 0.125, F16, RowKernel::Workgroup).unwrap()
            },
        },
        Case {
            name: "swiglu",
            shape: "1025x2048",
            flops: 0.0,
            bytes: 3.0 * 2.0 * 1025.0 * 2048.0,
            build: |pb, _| {
                let (a, b) = (input(pb, &[1025, 2048]), input(pb, &[1025, 2048]));
                binary(pb, a, b, Binary::SwiGlu).unwrap()
            },
        },
        Case {
            name: "resize bilinear",
            shape: "3x720x1280 -> 3x512x512",
            flops: 0.0,
            bytes: 2.0 * 3.0 * (720.0 * 1280.0 + 512.0 * 512.0),
            build: |pb, _| {
                let x = input(pb, &[3, 720, 1280]);
                resize(pb, x, (512, 512), Mode::Bilinear, F16).unwrap()
            },
        },
        // The decoder's hidden keys at the finest level: the fused kernel against the
        // f32 mask matmul (the plain core, as the decoder's 2 rows pick) and the resize.
        // Both are credited the matmul's FLOPs: at 64x64 from 128x128 the fused kernel's
        // taps are each pixel once, so the same products.
        Case {
            name: "mask_hide fused",
            shape: "2x256 @ 256x128x128 -> 64x64",
            flops: MASK_FLOPS,
            bytes: 0.0,
            build: |pb, _| {
                let (e, f) = mask_operands(pb);
                mask_hide(pb, e, f, (64, 64)).unwrap()
            },
        },
        Case {
            name: "mask_hide apart",
            shape: "2x256 @ 256x128x128 -> 64x64",
            flops: MASK_FLOPS,
            bytes: 0.0,
            build: |pb, _| {
                let (e, f) = mask_operands(pb);
                let flat = reshape(pb, f, &[256, 128 * 128]).unwrap();
                let opt = Matmul {
                    variant: Variant::Plain,
                    ..Default::default()
                };
                let l = matmul(pb, e, flat, &opt).unwrap();
                let l = reshape(pb, l, &[2, 128, 128]).unwrap();
                let hide = ResizeOpt {
                    then: Some(Unary::SigmoidBelowHalf),
                    ..Default::default()
                };
                resize_to(pb, l, (64, 64), Mode::Bilinear, DType::F32, hide).unwrap()
            },
        },
    ]
}

/// 2 queries' mask logits over 128 x 128 pixels from 256 channels, 2 FLOPs a product.
const MASK_FLOPS: f64 = 2.0 * 2.0 * 256.0 * 128.0 * 128.0;

/// The decoder's f32 mask embedding [2, 256] and mask features [256, 128, 128].
fn mask_operands(pb: &mut PlanBuilder) -> (TensorId, TensorId) {
    (stream(pb, &[2, 256]), stream(pb, &[256, 128, 128]))
}
