//! What matmul, conv2d and conv_transpose share: the GEMM core (`shaders/gemm.wgsl`),
//! its two variants, and the fused epilogue.

use super::activation::Activation;
use crate::error::{shape_err, Result};
use crate::gpu::coop::CoopShape;
use crate::gpu::{Bind, GpuContext, PlanBuilder, ShaderSource, TensorId};
use crate::tensor::DType;

pub(crate) const CORE: &str = include_str!("../../shaders/gemm.wgsl");
/// The cooperative-matrix core, on top of [`CORE`]'s helpers.
pub(crate) const COOP_CORE: &str = include_str!("../../shaders/gemm_coop.wgsl");
/// Rows of an 8x8 kernel's tile read once per 8-wide subgroup and broadcast
/// (`TiledBroadcast`, and the tiled attention on such adapters), or read by every
/// invocation.
pub(crate) const ROWS8_BROADCAST: &str = include_str!("../../shaders/rows8_broadcast.wgsl");
pub(crate) const ROWS8_NONE: &str = include_str!("../../shaders/rows8_none.wgsl");

/// Which GEMM core runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Variant {
    /// One invocation per output: simple enough to trust, the baseline for benchmarks.
    Plain,
    /// 64x64 workgroup tiles over 8x8 invocations, 8x8 register blocks, K through
    /// workgroup memory (f16 tiles for operands read as stored: [`Variant::source`]).
    #[default]
    Tiled,
    /// `Tiled`, with each 8-wide subgroup reading its row's A values once and sharing
    /// them by broadcast (`shaders/rows8_broadcast.wgsl`): on adapters whose subgroups
    /// are 8 wide ([`Variant::tiled`]). The 1025x768 @ 768x2048 GEMM ran 1.45 times as
    /// fast on Mesa 22.3's lavapipe and 1.15 times on Mesa 26's
    /// (`cargo bench --bench kernels "matmul tiled"`).
    TiledBroadcast,
    /// 64x64 workgroup tiles on cooperative matrices of the adapter's shape: f16 operands
    /// through workgroup memory, f32 accumulators (`shaders/gemm_coop.wgsl`).
    Coop(CoopShape),
}

/// Up to this many rows of A, the tiled core's 64-row tile is at least three quarters
/// padding: the plain core (a 16x16 block of outputs a workgroup) ran the mask decoder's
/// 2 x 256 @ 256 x 16384 5.9 and 3.9 times as fast on Mesa 26's and 22.3's lavapipe
/// (`cargo bench --bench kernels skinny`).
pub const SKINNY_ROWS: usize = 16;

impl Variant {
    /// The fastest core the context has for f16 operands: cooperative where the adapter
    /// has a usable configuration (and `OTDRIVE_COOP` is not `off`), else tiled.
    pub fn best(ctx: &GpuContext) -> Variant {
        ctx.coop.map_or(Variant::tiled(ctx), Variant::Coop)
    }

    /// The tiled core for this context: `TiledBroadcast` where subgroups are exactly 8
    /// wide (`shares_rows8`), else `Tiled`.
    pub fn tiled(ctx: &GpuContext) -> Variant {
        match shares_rows8(ctx) {
            true => Variant::TiledBroadcast,
            false => Variant::Tiled,
        }
    }

    /// [`Variant::best`] for operands of `a` and `b`: f32 operands never go through the
    /// f16 tiles of the cooperative core.
    pub fn for_operands(ctx: &GpuContext, a: DType, b: DType) -> Variant {
        match Variant::best(ctx) {
            Variant::Coop(_) if a != DType::F16 || b != DType::F16 => Variant::tiled(ctx),
            v => v,
        }
    }

    /// This core for a product with `m` rows of A: the tiled core gives way to the plain
    /// one up to [`SKINNY_ROWS`] rows.
    pub fn for_rows(self, m: usize) -> Variant {
        match self {
            Variant::Tiled | Variant::TiledBroadcast if m <= SKINNY_ROWS => Variant::Plain,
            v => v,
        }
    }

    /// A short name for reports: `plain`, `tiled`, `coop16`.
    pub fn name(self) -> String {
        match self {
            Variant::Plain => "plain".into(),
            Variant::Tiled => "tiled".into(),
            Variant::TiledBroadcast => "tiled-bcast".into(),
            Variant::Coop(c) => format!("coop{}", c.size),
        }
    }

    pub fn entry(self) -> &'static str {
        match self {
            Variant::Plain => "gemm_plain",
            Variant::Tiled | Variant::TiledBroadcast => "gemm_tiled",
            Variant::Coop(_) => "gemm_coop",
        }
    }

    /// Workgroup grid for an M x N output, `batch` times.
    pub fn groups(self, m: usize, n: usize, batch: usize) -> [u32; 3] {
        let tile = match self {
            Variant::Plain => 16,
            _ => 64,
        };
        [
            n.div_ceil(tile) as u32,
            m.div_ceil(tile) as u32,
            batch as u32,
        ]
    }

    /// A kernel file on top of this variant's core. `tiles`: the element types of the
    /// tiled core's workgroup tiles of A and B (`WTA`, `WTB`): f16 only where that
    /// operand's loads return f16 values unchanged, so that the tile holds them exactly.
    pub fn source(
        self,
        name: &'static str,
        kernel: &'static str,
        tiles: (DType, DType),
    ) -> ShaderSource {
        let src = match self {
            Variant::Coop(c) => c.define(ShaderSource::new(
                name,
                self.entry(),
                &[kernel, CORE, ROWS8_NONE, COOP_CORE],
            )),
            Variant::TiledBroadcast => {
                ShaderSource::new(name, self.entry(), &[kernel, CORE, ROWS8_BROADCAST])
            }
            _ => ShaderSource::new(name, self.entry(), &[kernel, CORE, ROWS8_NONE]),
        };
        src.alias("WTA", tiles.0.wgsl())
            .alias("WTB", tiles.1.wgsl())
    }

    /// Every variant worth validating: plain, both tiled forms, and cooperative at 8 and
    /// 16 with the subgroup sizes of lavapipe (8) and NVIDIA (32).
    pub fn all() -> Vec<Variant> {
        let mut v = vec![Variant::Plain, Variant::Tiled, Variant::TiledBroadcast];
        for (size, subgroup) in [(8, 8), (16, 32)] {
            v.push(Variant::Coop(CoopShape { size, subgroup }));
        }
        v
    }
}

/// Whether 8x8 kernels share their rows' values through subgroups
/// (`shaders/rows8_broadcast.wgsl`): where subgroups are exactly 8 wide. lavapipe's are;
/// GPUs read a value that a whole row of invocations shares as one load already.
pub(crate) fn shares_rows8(ctx: &GpuContext) -> bool {
    let i = &ctx.info;
    ctx.has_subgroups() && i.subgroup_min_size == 8 && i.subgroup_max_size == 8
}

/// Whether the tiled or cooperative core reads `t`, an operand whose contiguous dim (K,
/// or N for a B stored [K, N]) is `len`, four elements at a time (`VEC_A` / `VEC_B` in
/// `shaders/gemm.wgsl`): where `len` is a multiple of 4, so every run of four starts a
/// vec4, and `t` starts 16-byte aligned. The plain core reads singly.
pub(crate) fn reads_vec4(pb: &PlanBuilder, v: Variant, t: TensorId, len: usize) -> bool {
    v != Variant::Plain && len.is_multiple_of(4) && pb.vec4_aligned(t)
}

/// The `VEC_A` (or `VEC_B`) values core `v` is built with, for validation.
pub(crate) fn vec4_choices(v: Variant) -> &'static [bool] {
    match v {
        Variant::Plain => &[false],
        _ => &[false, true],
    }
}

/// The binding of an operand read four at a time: `t` where it is, else nothing bound
/// (a vec4 array over a short tensor would be smaller than one element).
pub(crate) fn vec4_bind(t: TensorId, vec4: bool) -> Bind {
    if vec4 {
        Bind::Read(t)
    } else {
        Bind::Unused
    }
}

/// What a GEMM kernel applies to each accumulated output: `act(acc + bias) + residual`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue {
    /// One value per output column (matmul) or output channel (convolutions).
    pub bias: Option<TensorId>,
    pub act: Activation,
    /// A tensor of the output's shape, added after the activation.
    pub residual: Option<TensorId>,
}

impl Epilogue {
    /// Declares `HAS_BIAS`, `HAS_RES` and `ACT` for the shader.
    pub(crate) fn define(&self, src: ShaderSource) -> ShaderSource {
        define(src, self.bias.is_some(), self.residual.is_some(), self.act)
    }

    /// Checks the bias (`bias_len` values of `bias_dtype`) and the residual (the output's shape
    /// and dtype), naming `op` in the error.
    pub(crate) fn check(
        &self,
        pb: &PlanBuilder,
        op: &'static str,
        bias_len: usize,
        bias_dtype: DType,
        out_shape: &[usize],
        out_dtype: DType,
    ) -> Result<()> {
        let wanted = [
            ("bias", self.bias, vec![bias_len], bias_dtype),
            ("residual", self.residual, out_shape.to_vec(), out_dtype),
        ];
        for (what, id, shape, dtype) in wanted {
            let Some(id) = id else { continue };
            if pb.shape(id) != shape || pb.dtype(id) != dtype {
                let got = (pb.shape(id), pb.dtype(id));
                return Err(shape_err(
                    op,
                    format!("{what} {:?} {:?} must be {shape:?} {dtype:?}", got.0, got.1),
                ));
            }
        }
        Ok(())
    }

    /// The six bindings every GEMM kernel declares: params, A, B, bias, residual, C.
    pub(crate) fn binds(
        &self,
        params: &[usize],
        a: TensorId,
        b: TensorId,
        c: TensorId,
    ) -> Vec<Bind> {
        let optional = |t: Option<TensorId>| t.map_or(Bind::Unused, Bind::Read);
        vec![
            Bind::Params(params.iter().map(|&v| v as u32).collect()),
            Bind::Read(a),
            Bind::Read(b),
            optional(self.bias),
            optional(self.residual),
            Bind::Write(c),
        ]
    }

    /// CPU reference of the epilogue on one output.
    pub fn apply(act: Activation, acc: f32, bias: Option<f32>, residual: Option<f32>) -> f32 {
        act.apply(acc + bias.unwrap_or(0.0)) + residual.unwrap_or(0.0)
    }
}

fn define(src: ShaderSource, bias: bool, res: bool, act: Activation) -> ShaderSource {
    src.bool("HAS_BIAS", bias)
        .bool("HAS_RES", res)
        .u32("ACT", act.code())
}

/// `src` under every epilogue: each flag combination and activation, for validation.
pub(crate) fn with_every_epilogue(src: ShaderSource) -> Vec<ShaderSource> {
    epilogue_variants()
        .into_iter()
        .map(|(b, r, a)| define(src.clone(), b, r, a))
        .collect()
}

/// Epilogue variants worth validating: every flag combination and activation.
fn epilogue_variants() -> Vec<(bool, bool, Activation)> {
    let mut v = Vec::new();
    for bias in [false, true] {
        for res in [false, true] {
            for act in [
                Activation::None,
                Activation::Gelu,
                Activation::Silu,
                Activation::Relu,
            ] {
                v.push((bias, res, act));
            }
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skinny_products_leave_the_tiled_core_for_the_plain_one() {
        assert_eq!(Variant::Tiled.for_rows(2), Variant::Plain);
        assert_eq!(Variant::Tiled.for_rows(SKINNY_ROWS), Variant::Plain);
        assert_eq!(Variant::Tiled.for_rows(SKINNY_ROWS + 1), Variant::Tiled);
        let b = Variant::TiledBroadcast;
        assert_eq!(
            (b.for_rows(SKINNY_ROWS), b.for_rows(17)),
            (Variant::Plain, b)
        );
        let coop = Variant::Coop(CoopShape {
            size: 8,
            subgroup: 8,
        });
        assert_eq!(coop.for_rows(2), coop);
    }

    #[test]
    fn operands_are_read_four_at_a_time_only_along_multiples_of_four() {
        let mut pb = PlanBuilder::new(crate::testing::gpu());
        let t = pb.input("t", &[8, 36], DType::F16);
        assert!(reads_vec4(&pb, Variant::Tiled, t, 36));
        assert!(!reads_vec4(&pb, Variant::Tiled, t, 45));
        assert!(!reads_vec4(&pb, Variant::Plain, t, 36));
        assert!(matches!(vec4_bind(t, false), Bind::Unused));
        assert!(matches!(vec4_bind(t, true), Bind::Read(r) if r == t));
    }
}
