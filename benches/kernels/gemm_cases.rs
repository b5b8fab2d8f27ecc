//! The GEMM-core cases: the network's largest GEMMs and the other shapes its cores
//! run, each on every core the adapter has.

use super::inputs::{input, mm, stream, weight};
use otdrive::gpu::{PlanBuilder, TensorId};
use otdrive::ops::activation::Activation;
use otdrive::ops::conv2d::{conv2d, Conv2d};
use otdrive::ops::conv_transpose::conv_transpose;
use otdrive::ops::gemm::{Epilogue, Variant};
use otdrive::ops::layer_norm::{layer_norm, swiglu_layer_norm};
use otdrive::ops::matmul::{linear_planes, matmul, Matmul, OutNorm, Prologue, RowNorm};
use otdrive::ops::RowKernel;
use otdrive::testing::Rng;
use otdrive::DType::F16;

/// One GEMM-core benchmark, run on every core the adapter has.
pub(crate) struct GemmCase {
    pub(crate) name: &'static str,
    pub(crate) shape: &'static str,
    pub(crate) flops: f64,
    pub(crate) build: fn(&mut PlanBuilder, &mut Rng, Variant) -> TensorId,
}

/// The network's largest GEMMs, and the other shapes its cores run.
pub(crate) fn gemm_cases() -> Vec<GemmCase> {
    vec![
        GemmCase {
            name: "matmul",
            shape: "1025x768 @ 768x2048",
            flops: 2.0 * 1025.0 * 768.0 * 2048.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[1025, 768]), weight(pb, r, &[2048, 768]));
                matmul(pb, x, w, &mm(v)).unwrap()
            },
        },
        // The frame's situation: 24 GEMMs of one shape in a row, each with its own
        // weights (72 MiB of them), so no weight matrix is warm in cache when it runs.
        // Every output is kept: the plan drops a dispatch whose output nothing reads.
        GemmCase {
            name: "matmul cold",
            shape: "24x (1025x768 @ 768x2048)",
            flops: 24.0 * 2.0 * 1025.0 * 768.0 * 2048.0,
            build: |pb, r, v| {
                let x = input(pb, &[1025, 768]);
                let mut last = x;
                for _ in 0..24 {
                    let w = weight(pb, r, &[2048, 768]);
                    last = matmul(pb, x, w, &mm(v)).unwrap();
                    pb.keep(last);
                }
                last
            },
        },
        // The mask decoder's einsum, [queries, C] @ [C, H*W] at the 128x128 level: two
        // rows, which a 64-row tile mostly pads.
        GemmCase {
            name: "matmul skinny",
            shape: "2x256 @ 256x16384",
            flops: 2.0 * 2.0 * 256.0 * 16384.0,
            build: |pb, _, v| {
                let (m, f) = (input(pb, &[2, 256]), input(pb, &[256, 16384]));
                let opt = Matmul {
                    variant: v,
                    ..Default::default()
                };
                matmul(pb, m, f, &opt).unwrap()
            },
        },
        // EVA02's q, k and v as the frame runs them: one GEMM over the stacked weights.
        GemmCase {
            name: "linear_planes",
            shape: "1025x768 @ 3x (768x768)",
            flops: 2.0 * 1025.0 * 768.0 * 3.0 * 768.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[1025, 768]), weight(pb, r, &[3, 768, 768]));
                linear_planes(pb, x, Prologue::None, w, None, F16, v, None).unwrap()[2]
            },
        },
        // EVA02's norm2 -> w1, w2 on its f32 stream: the norm in the GEMM's prologue
        // against the norm's own dispatch (f16 out) and then the GEMM.
        GemmCase {
            name: "normed w1w2 fused",
            shape: "ln(1025x768) @ 2x (768x2048)",
            flops: 2.0 * 1025.0 * 768.0 * 2.0 * 2048.0,
            build: |pb, r, v| {
                let (x, w) = (stream(pb, &[1025, 768]), weight(pb, r, &[2, 2048, 768]));
                let g = weight(pb, r, &[768]);
                let norm = Prologue::Norm(RowNorm {
                    gamma: g,
                    beta: g,
                    eps: 1e-6,
                    gate: None,
                    partials: None,
                });
                linear_planes(pb, x, norm, w, None, F16, v, None).unwrap()[1]
            },
        },
        GemmCase {
            name: "normed w1w2 apart",
            shape: "ln(1025x768) @ 2x (768x2048)",
            flops: 2.0 * 1025.0 * 768.0 * 2.0 * 2048.0,
            build: |pb, r, v| {
                let (x, w) = (stream(pb, &[1025, 768]), weight(pb, r, &[2, 2048, 768]));
                let g = weight(pb, r, &[768]);
                let h = layer_norm(pb, x, g, g, 1e-6, Some(F16)).unwrap();
                linear_planes(pb, h, Prologue::None, w, None, F16, v, None).unwrap()[1]
            },
        },
        // EVA02's ffn_ln -> w3: SwiGLU's product normalised as the GEMM reads it, against
        // the gated norm's own dispatch and then the GEMM.
        GemmCase {
            name: "gated w3 fused",
            shape: "ln(silu(g1) g2) @ 2048x768",
            flops: 2.0 * 1025.0 * 2048.0 * 768.0,
            build: |pb, r, v| {
                let (g1, g2) = (stream(pb, &[1025, 2048]), stream(pb, &[1025, 2048]));
                let (w, g) = (weight(pb, r, &[768, 2048]), weight(pb, r, &[2048]));
                let opt = Matmul {
                    prologue: Prologue::Norm(RowNorm {
                        gamma: g,
                        beta: g,
                        eps: 1e-6,
                        gate: Some(g2),
                        partials: None,
                    }),
                    ..mm(v)
                };
                matmul(pb, g1, w, &opt).unwrap()
            },
        },
        GemmCase {
            name: "gated w3 apart",
            shape: "ln(silu(g1) g2) @ 2048x768",
            flops: 2.0 * 1025.0 * 2048.0 * 768.0,
            build: |pb, r, v| {
                let (g1, g2) = (stream(pb, &[1025, 2048]), stream(pb, &[1025, 2048]));
                let (w, g) = (weight(pb, r, &[768, 2048]), weight(pb, r, &[2048]));
                let k = RowKernel::Auto;
                let h = swiglu_layer_norm(pb, g1, g2, (g, g), 1e-6, Some(F16), k).unwrap();
                matmul(pb, h, w, &mm(v)).unwrap()
            },
        },
        // The pixel decoder's post-norm Linears (out_proj: its 5376 tokens, K = N = 256,
        // plus the residual): the LayerNorm of the output in the GEMM's dispatch (the
        // tiles kernel on the tiled cores, the rows kernel on the others) against the
        // GEMM and then the norm's own dispatch.
        GemmCase {
            name: "postnorm fused",
            shape: "ln(5376x256 @ 256x256 + r)",
            flops: 2.0 * 5376.0 * 256.0 * 256.0,
            build: |pb, r, v| post_norm(pb, r, v, true),
        },
        GemmCase {
            name: "postnorm apart",
            shape: "ln(5376x256 @ 256x256 + r)",
            flops: 2.0 * 5376.0 * 256.0 * 256.0,
            build: |pb, r, v| post_norm(pb, r, v, false),
        },
        GemmCase {
            name: "matmul",
            shape: "5376x256 @ 256x1536",
            flops: 2.0 * 5376.0 * 256.0 * 1536.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[5376, 256]), weight(pb, r, &[1536, 256]));
                matmul(pb, x, w, &mm(v)).unwrap()
            },
        },
        GemmCase {
            name: "conv2d 3x3",
            shape: "256x128x128 -> 256x128x128",
            flops: 2.0 * 256.0 * 16384.0 * 2304.0,
            build: |pb, r, v| {
                let (x, w) = (
                    input(pb, &[256, 128, 128]),
                    weight(pb, r, &[256, 256, 3, 3]),
                );
                let opt = Conv2d {
                    pad: 1,
                    variant: v,
                    ..Default::default()
                };
                conv2d(pb, x, w, &opt).unwrap()
            },
        },
        GemmCase {
            name: "conv_transpose 2x2",
            shape: "768x64x64 -> 768x128x128",
            flops: 2.0 * 3072.0 * 4096.0 * 768.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[768, 64, 64]), weight(pb, r, &[768, 768, 2, 2]));
                let ep = Epilogue {
                    act: Activation::Gelu,
                    ..Default::default()
                };
                conv_transpose(pb, x, w, &ep, v).unwrap()
            },
        },
        GemmCase {
            name: "conv2d patch16",
            shape: "3x512x512 -> 768x32x32",
            flops: 2.0 * 768.0 * 1024.0 * 768.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[3, 512, 512]), weight(pb, r, &[768, 3, 16, 16]));
                let opt = Conv2d {
                    stride: 16,
                    out_tokens: true,
                    variant: v,
                    ..Default::default()
                };
                conv2d(pb, x, w, &opt).unwrap()
            },
        },
        GemmCase {
            name: "conv2d 3x3 s2",
            shape: "768x32x32 -> 768x16x16",
            flops: 2.0 * 768.0 * 256.0 * 6912.0,
            build: |pb, r, v| {
                let (x, w) = (input(pb, &[768, 32, 32]), weight(pb, r, &[768, 768, 3, 3]));
                let opt = Conv2d {
                    stride: 2,
                    pad: 1,
                    variant: v,
                    ..Default::default()
                };
                conv2d(pb, x, w, &opt).unwrap()
            },
        },
    ]
}

/// The pixel decoder's out_proj and its post-norm, `ln(x @ w^T + r)` on 5376 tokens of
/// 256: the norm in the GEMM's dispatch where `fused`, else its own dispatch after it.
fn post_norm(pb: &mut PlanBuilder, r: &mut Rng, v: Variant, fused: bool) -> TensorId {
    let (x, res) = (input(pb, &[5376, 256]), input(pb, &[5376, 256]));
    let (w, g) = (weight(pb, r, &[256, 256]), weight(pb, r, &[256]));
    let opt = Matmul {
        epilogue: Epilogue {
            residual: Some(res),
            ..Default::default()
        },
        out_norm: fused.then_some(OutNorm {
            gamma: g,
            beta: g,
            eps: 1e-5,
        }),
        ..mm(v)
    };
    let y = matmul(pb, x, w, &opt).unwrap();
    if fused {
        return y;
    }
    layer_norm(pb, y, g, g, 1e-5, None).unwrap()
}
