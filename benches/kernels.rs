//! Kernel micro-benchmark: GFLOPS (and GB/s where memory-bound) per kernel and shape on
//! the current adapter, with every GEMM core it has (plain, tiled, cooperative) side by
//! side in one run at the network's largest GEMM shapes.
//!
//!     cargo bench --bench kernels                 # every case
//!     cargo bench --bench kernels -- matmul       # cases whose name contains "matmul"
//!     cargo bench --bench kernels -- "cold tiled" # a GEMM case on one core
//!     cargo bench --bench kernels -- --iters 10   # more timed runs per case (default 3)
//!
//! The best GEMM rate printed last is this adapter's roofline for the model's figures;
//! the memory-bound kernels' GB/s are also given as a share of the copy kernel's
//! (`layout::copy_of`, run first in every invocation), and the adapter's own buffer
//! copy is printed above them.

use otdrive::gpu::timing::{measure, Clock};
use otdrive::gpu::{GpuContext, PlanBuilder, TensorId};
use otdrive::ops::activation::Activation;
use otdrive::ops::attention::{attention, Attention, Kernel};
use otdrive::ops::conv2d::{conv2d, Conv2d};
use otdrive::ops::conv_transpose::conv_transpose;
use otdrive::ops::deform_attn::{deform_attn, reference_points, DeformAttn};
use otdrive::ops::elementwise::{binary, Binary};
use otdrive::ops::gemm::{Epilogue, Variant};
use otdrive::ops::group_norm::group_norm;
use otdrive::ops::layer_norm::{layer_norm, layer_norm_with, swiglu_layer_norm};
use otdrive::ops::layout::copy_of;
use otdrive::ops::matmul::{linear_planes, matmul, matmul_with_stats, Matmul, Prologue, RowNorm};
use otdrive::ops::resize::{resize, Mode};
use otdrive::ops::softmax::{softmax, softmax_with};
use otdrive::ops::RowKernel;
use otdrive::testing::Rng;
use otdrive::DType::{self, F16};

/// One benchmark: a name, a shape description, work counts, and how to record it.
struct Case {
    name: &'static str,
    shape: &'static str,
    flops: f64,
    bytes: f64,
    build: fn(&mut PlanBuilder, &mut Rng) -> TensorId,
}

fn input(pb: &mut PlanBuilder, shape: &[usize]) -> TensorId {
    pb.input("x", shape, F16)
}

/// An f32 activation, as the backbones' residual streams and branches are.
fn stream(pb: &mut PlanBuilder, shape: &[usize]) -> TensorId {
    pb.input("x", shape, DType::F32)
}

fn weight(pb: &mut PlanBuilder, rng: &mut Rng, shape: &[usize]) -> TensorId {
    let t = rng.tensor(shape, 0.05, F16);
    pb.constant("w", &t, F16)
}

fn mm(v: Variant) -> Matmul {
    Matmul {
        trans_b: true,
        variant: v,
        ..Default::default()
    }
}

/// One GEMM-core benchmark, run on every core the adapter has.
struct GemmCase {
    name: &'static str,
    shape: &'static str,
    flops: f64,
    build: fn(&mut PlanBuilder, &mut Rng, Variant) -> TensorId,
}

/// EVA02's `x + proj(a)` (f32 stream, tiled core) and then `w1, w2` of its norm, with the
/// norm from the projection's row partials (`partials`) or as its own dispatch (f32 out,
/// as `Precision::gemm_in` has it).
fn stream_then_norm(pb: &mut PlanBuilder, r: &mut Rng, partials: bool) -> TensorId {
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

/// The network's largest GEMMs, and the other shapes its cores run.
fn gemm_cases() -> Vec<GemmCase> {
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

/// EVA02's self-attention: 1025 tokens, 12 heads of 64.
fn eva02_attention(pb: &mut PlanBuilder, kernel: Kernel) -> TensorId {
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

fn cases() -> Vec<Case> {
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
        // output once (the bilinear reads of value hit each row several times).
        Case {
            name: "deform_attn",
            shape: "5376q, 8x32, 3 levels x 4",
            flops: 0.0,
            bytes: 5376.0 * (2.0 * (256.0 + 192.0 + 96.0 + 256.0) + 4.0 * 2.0),
            build: |pb, r| {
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
                deform_attn(pb, value, offsets, logits, refs, &geometry).unwrap()
            },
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
    ]
}

/// The adapter's own copy rate, GB/s (bytes read plus written): `copy_buffer_to_buffer`
/// of 50 MB, the median of `iters` wall-clock runs from submit to completion.
fn buffer_copy_gbs(ctx: &GpuContext, iters: usize) -> f64 {
    let bytes = 2 * 12300 * 1024 * 2; // the copy case's f16 [12300, 1024]
    let buffer = |usage| {
        ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bench.copy"),
            size: bytes,
            usage,
            mapped_at_creation: false,
        })
    };
    let src = buffer(wgpu::BufferUsages::COPY_SRC);
    let dst = buffer(wgpu::BufferUsages::COPY_DST);
    let mut times = Vec::new();
    for i in 0..=iters {
        let t = std::time::Instant::now();
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&src, 0, &dst, 0, bytes);
        ctx.queue.submit([enc.finish()]);
        ctx.wait().unwrap();
        if i > 0 {
            times.push(t.elapsed().as_secs_f64()); // the first is a warm-up
        }
    }
    times.sort_by(f64::total_cmp);
    2.0 * bytes as f64 / times[times.len() / 2] / 1e9
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut iters = 3;
    let mut filter: Option<String> = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--iters" => iters = it.next().and_then(|v| v.parse().ok()).unwrap_or(iters),
            "--bench" => {} // cargo bench passes this
            other => filter = Some(other.to_string()),
        }
    }
    let ctx = match GpuContext::new() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "adapter: {} ({:?}, {})",
        ctx.info.name, ctx.info.backend, ctx.info.driver_info
    );
    println!("timed runs per case: {iters} (median)\n");
    println!(
        "{:<20} {:<26} {:>11} {:>9} {:>9} {:>8}",
        "kernel", "shape", "ms", "GFLOPS", "GB/s", "of copy"
    );
    let mut rng = Rng::new(1);
    let mut best: Option<(f64, String)> = None;
    let mut clock = Clock::Wall;
    let mut cores = vec![Variant::Plain, Variant::Tiled];
    if Variant::tiled(&ctx) != Variant::Tiled {
        cores.push(Variant::tiled(&ctx));
    }
    cores.extend(ctx.coop.map(Variant::Coop));
    for c in gemm_cases() {
        for &v in &cores {
            // The filter matches the name with the core, as "matmul cold tiled".
            let name = format!("{} {}", c.name, v.name());
            if filter.as_ref().is_some_and(|f| !name.contains(f.as_str())) {
                continue;
            }
            let mut pb = PlanBuilder::new(&ctx);
            let out = (c.build)(&mut pb, &mut rng, v);
            pb.keep(out);
            let plan = pb.finish().unwrap_or_else(|e| panic!("{}: {e}", c.name));
            let m = measure(&ctx, &plan, 1, iters).unwrap_or_else(|e| panic!("{}: {e}", c.name));
            clock = m.clock;
            let g = c.flops / (m.median_ms / 1e3) / 1e9;
            println!(
                "{name:<20} {:<26} {:>11.3} {g:>9.2} {:>9}",
                c.shape, m.median_ms, "-"
            );
            if best.as_ref().is_none_or(|(b, _)| g > *b) {
                best = Some((g, format!("{name} {}", c.shape)));
            }
        }
    }
    let adapter_copy = buffer_copy_gbs(&ctx, iters);
    println!(
        "{:<20} {:<26} {:>11} {:>9} {adapter_copy:>9.2} {:>8}",
        "copy_buffer_to_buffer", "50 MB", "-", "-", "-"
    );
    let mut copy_gbs: Option<f64> = None;
    // The broadcast kernels need subgroups exactly 8 wide (as the tiled-bcast GEMM core).
    let bcast = Variant::tiled(&ctx) == Variant::TiledBroadcast;
    for c in cases()
        .iter()
        .filter(|c| c.name == "copy" || filter.as_ref().is_none_or(|f| c.name.contains(f.as_str())))
        .filter(|c| bcast || !c.name.contains("bcast"))
    {
        let mut pb = PlanBuilder::new(&ctx);
        let out = (c.build)(&mut pb, &mut rng);
        pb.keep(out);
        let plan = pb.finish().unwrap_or_else(|e| panic!("{}: {e}", c.name));
        let m = measure(&ctx, &plan, 1, iters).unwrap_or_else(|e| panic!("{}: {e}", c.name));
        clock = m.clock;
        let s = m.median_ms / 1e3;
        let gflops = (c.flops > 0.0).then(|| c.flops / s / 1e9);
        let gbs = (c.bytes > 0.0).then(|| c.bytes / s / 1e9);
        if c.name == "copy" {
            copy_gbs = gbs;
        }
        let of_copy = gbs.zip(copy_gbs).map(|(g, c)| g / c);
        let show = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        println!(
            "{:<20} {:<26} {:>11.3} {:>9} {:>9} {:>8}",
            c.name,
            c.shape,
            m.median_ms,
            show(gflops),
            show(gbs),
            show(of_copy)
        );
    }
    println!("\nclock: {clock:?}");
    if let Some((g, what)) = best {
        println!("best GEMM: {g:.2} GFLOPS ({what})");
    }
}
