//! How [`super::matmul`]'s shader is put together: the GEMM core, then one part each for
//! the prologue's row norm, the epilogue's rotation and the output rows' statistics, and
//! the defines of how A and B are read; and every variant the op can create, for shader
//! validation.

use super::gemm::{self, Variant};
use super::norm::{rows_norm_source, tiles_norm_source};
use super::Prologue;
use crate::gpu::{PlanBuilder, ShaderSource};
use crate::tensor::DType;

const SHADER: &str = include_str!("../../shaders/matmul.wgsl");
/// The prologue's row norm ([`super::RowNorm`]), or none: one of these follows [`SHADER`].
const NORM: &str = include_str!("../../shaders/matmul_norm.wgsl");
const NO_NORM: &str = include_str!("../../shaders/matmul_no_norm.wgsl");
/// Where the norm's statistics come from: one of these follows [`NORM`].
const NORM_ROWS: &str = include_str!("../../shaders/matmul_norm_rows.wgsl");
const NORM_PARTIALS: &str = include_str!("../../shaders/matmul_norm_partials.wgsl");
/// The tiled and coop cores' end: the output rows' partial statistics
/// ([`super::matmul_with_stats`]), or nothing: one of these follows the rotation's part.
const STATS: &str = include_str!("../../shaders/matmul_stats.wgsl");
const NO_STATS: &str = include_str!("../../shaders/matmul_no_stats.wgsl");
/// The epilogue's rotation ([`super::PlaneRope`]), or none: one of these follows the norm's part.
const ROPE: &str = include_str!("../../shaders/matmul_rope.wgsl");
const NO_ROPE: &str = include_str!("../../shaders/matmul_no_rope.wgsl");

/// How A is read, for [`source`]: the dtype of the tensor added to A, or of SwiGLU's
/// gate, and of the row norm's weights, each if any; whether the norm's statistics come
/// from partials.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct ReadsA {
    add: Option<DType>,
    gate: Option<DType>,
    norm: Option<DType>,
    partials: bool,
}

impl ReadsA {
    pub(super) fn of(pb: &PlanBuilder, p: &Prologue) -> Self {
        match *p {
            Prologue::None => Self::default(),
            Prologue::Add(t, _) | Prologue::AddFrom(t, _) => ReadsA {
                add: Some(pb.dtype(t)),
                ..Self::default()
            },
            Prologue::Norm(n) => ReadsA {
                gate: n.gate.map(|g| pb.dtype(g)),
                norm: Some(pb.dtype(n.gamma)),
                partials: n.partials.is_some(),
                ..Self::default()
            },
        }
    }
}

/// `reads`: how A is read; `vec4`: whether A and B are read four at a time
/// ([`gemm::reads_vec4`]); `rope`: [`super::PlaneRope`] in the epilogue; `stats`: the output
/// rows' partial statistics after it.
pub(super) fn source(
    v: Variant,
    trans_b: bool,
    reads: ReadsA,
    (ta, tb, ty): (DType, DType, DType),
    vec4: (bool, bool),
    rope: bool,
    stats: bool,
) -> ShaderSource {
    // A's tile holds f16 only where A is read as stored: an added tensor, a gate or a
    // norm makes f32 values that the tile must not round.
    let a_as_stored = reads.add.is_none() && reads.gate.is_none() && reads.norm.is_none();
    let wta = if a_as_stored { ta } else { DType::F32 };
    let mut src = v.source("matmul", SHADER, (wta, tb));
    src = match (reads.norm, reads.partials) {
        (None, _) => src.part(NO_NORM),
        (Some(_), false) => src.part(NORM).part(NORM_ROWS),
        (Some(_), true) => src.part(NORM).part(NORM_PARTIALS),
    };
    let src = src
        .part(if rope { ROPE } else { NO_ROPE })
        .part(if stats { STATS } else { NO_STATS })
        .bool("TRANS_B", trans_b)
        .bool("VEC_A", vec4.0)
        .bool("VEC_B", vec4.1)
        .bool("HAS_ADD", reads.add.is_some())
        .bool("GATED", reads.gate.is_some())
        .alias("TA2", reads.add.or(reads.gate).unwrap_or(ta).wgsl())
        .alias("TA", ta.wgsl())
        .alias("TB", tb.wgsl())
        .alias("TY", ty.wgsl())
        .bool("Y_HALF", ty == DType::F16);
    match reads.norm {
        Some(tw) => src.alias("TW", tw.wgsl()),
        None => src,
    }
}

/// Every variant [`super::matmul`] can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut out = Vec::new();
    for v in Variant::all() {
        for t in [false, true] {
            // (a, b, output): f16 weights under f16 or f32 activations, and the f32
            // mask features of the decoder's einsum as b.
            for (ta, tb, ty) in [
                (DType::F16, DType::F16, DType::F16),
                (DType::F32, DType::F16, DType::F32),
                (DType::F16, DType::F16, DType::F32),
                (DType::F16, DType::F32, DType::F16),
                (DType::F16, DType::F32, DType::F32),
                (DType::F32, DType::F32, DType::F32),
            ] {
                if matches!(v, Variant::Coop(_)) && (ta, tb) != (DType::F16, DType::F16) {
                    continue; // f32 operands take the tiled core
                }
                // An added A (either dtype) only in Linear layout, where the model uses it.
                let adds = [None, Some(DType::F16), Some(DType::F32)];
                for add in adds.into_iter().filter(|a| t || a.is_none()) {
                    let reads = ReadsA {
                        add,
                        ..ReadsA::default()
                    };
                    for &va in gemm::vec4_choices(v) {
                        for &vb in gemm::vec4_choices(v) {
                            let src = source(v, t, reads, (ta, tb, ty), (va, vb), false, false);
                            out.extend(gemm::with_every_epilogue(src));
                        }
                    }
                }
                // RoPE in EVA02's q, k, v: Linear layout, no embedding, tiled or coop.
                if t && v != Variant::Plain {
                    let src = source(
                        v,
                        t,
                        ReadsA::default(),
                        (ta, tb, ty),
                        (true, true),
                        true,
                        false,
                    );
                    out.extend(gemm::with_every_epilogue(src));
                }
            }
        }
        // A row norm (SwiGLU-gated or not) in front of a Linear layer, with or without
        // RoPE: f16 weights under an f16 or f32 stream, on every core (the cooperative
        // one converts an f32 stream to f16 as it stages the normalised rows).
        for ta in [DType::F16, DType::F32] {
            for gate in [None, Some(ta)] {
                let reads = ReadsA {
                    gate,
                    norm: Some(DType::F16),
                    ..ReadsA::default()
                };
                for &va in gemm::vec4_choices(v) {
                    for rope in [false, true]
                        .into_iter()
                        .filter(|r| !r || v != Variant::Plain)
                    {
                        let types = (ta, DType::F16, ta);
                        let src = source(v, true, reads, types, (va, va), rope, false);
                        out.extend(gemm::with_every_epilogue(src));
                        // The same norm from partials (no gate), as EVA02's f32 stream
                        // feeds it.
                        if gate.is_none() {
                            let reads = ReadsA {
                                partials: true,
                                ..reads
                            };
                            let src = source(v, true, reads, types, (va, va), rope, false);
                            out.extend(gemm::with_every_epilogue(src));
                        }
                    }
                }
            }
        }
    }
    // The output row norm's rows kernel: Linear layout, f16 weights, an f16 or f32 stream.
    for t in [DType::F16, DType::F32] {
        let src = source(
            Variant::Plain,
            true,
            ReadsA::default(),
            (t, DType::F16, t),
            (false, false),
            false,
            false,
        );
        let variants = gemm::with_every_epilogue(src).into_iter();
        out.extend(variants.map(|s| rows_norm_source(s, DType::F16)));
        // Its tiles kernel, on the tiled cores.
        for v in [Variant::Tiled, Variant::TiledBroadcast] {
            for &va in gemm::vec4_choices(v) {
                let types = (t, DType::F16, t);
                let src = source(v, true, ReadsA::default(), types, (va, va), false, false);
                let variants = gemm::with_every_epilogue(src).into_iter();
                out.extend(variants.map(|s| tiles_norm_source(s, DType::F16)));
            }
        }
    }
    // Partial row statistics of a residual Linear's output (EVA02's f32 stream, under f16
    // or f32 activations) on both tiled cores, and f16 ones on the cooperative core.
    for v in Variant::all().into_iter().filter(|v| *v != Variant::Plain) {
        for ta in [DType::F16, DType::F32] {
            if matches!(v, Variant::Coop(_)) && ta == DType::F32 {
                continue; // f32 operands take the tiled core
            }
            let types = (ta, DType::F16, DType::F32);
            let src = source(v, true, ReadsA::default(), types, (true, true), false, true);
            out.extend(gemm::with_every_epilogue(src));
        }
    }
    out
}
