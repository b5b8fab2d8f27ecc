//! One file per op: shape checks, the dispatch it records into a plan, its CPU reference
//! (f32, plain loops) and its tests against that reference on the GPU.

pub mod activation;
pub mod attention;
pub mod attn_rows;
pub mod barycentric;
pub mod conv2d;
pub mod conv_transpose;
pub mod cosine;
pub mod d2nt;
pub mod deform_attn;
pub mod elementwise;
pub mod gemm;
pub mod group_norm;
pub mod layer_norm;
pub mod layout;
pub mod mask_hide;
pub mod matmul;
pub mod mlp_rows;
pub mod preprocess;
pub mod probe;
pub mod reads;
pub mod resize;
pub mod rope;
pub mod rows;
pub mod seg_map;
pub mod sinkhorn;
pub mod soft_union;
pub mod softmax;
pub mod tokens;

use crate::error::{shape_err, Result};
use crate::gpu::{PlanBuilder, ShaderSource, TensorId};

/// Checks a norm's affine parameters: `gamma` and `beta` both [len], of one dtype.
pub(crate) fn check_affine(
    pb: &PlanBuilder,
    op: &'static str,
    gamma: TensorId,
    beta: TensorId,
    len: usize,
    x_shape: &[usize],
) -> Result<()> {
    for (what, id) in [("gamma", gamma), ("beta", beta)] {
        if pb.shape(id) != [len] {
            return Err(shape_err(
                op,
                format!(
                    "{what} {:?} must be [{len}] for x {x_shape:?}",
                    pb.shape(id)
                ),
            ));
        }
    }
    if pb.dtype(gamma) != pb.dtype(beta) {
        return Err(shape_err(op, "gamma and beta differ in dtype"));
    }
    Ok(())
}

/// How a row-wise reduction kernel (layer norm, softmax) spreads its rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RowKernel {
    /// `Subgroup` where the adapter has subgroups, else `Workgroup`.
    #[default]
    Auto,
    /// One workgroup of 256 per row, reductions through workgroup memory (`reduce.wgsl`,
    /// ten barriers each): the fallback.
    Workgroup,
    /// One row per subgroup in workgroups of [`SUBGROUP_ROWS_WG`], `subgroupAdd` and
    /// `subgroupMax`, no barriers.
    Subgroup,
}

/// Invocations per workgroup of the subgroup row kernels.
pub const SUBGROUP_ROWS_WG: u32 = 64;

impl RowKernel {
    /// The kernel `op` runs on this adapter: `Auto` resolved, `Subgroup` without
    /// subgroups an error.
    pub(crate) fn resolve(self, ctx: &crate::gpu::GpuContext, op: &'static str) -> Result<Self> {
        match self {
            RowKernel::Auto if ctx.has_subgroups() => Ok(RowKernel::Subgroup),
            RowKernel::Auto => Ok(RowKernel::Workgroup),
            RowKernel::Subgroup if !ctx.has_subgroups() => Err(shape_err(
                op,
                "the subgroup kernel needs SUBGROUP, which this adapter lacks",
            )),
            k => Ok(k),
        }
    }

    /// The grid for `rows` rows: one workgroup each, or, for `Subgroup`, one row per
    /// subgroup in workgroups of [`SUBGROUP_ROWS_WG`] ([`subgroup_rows_grid`]).
    pub(crate) fn groups(self, ctx: &crate::gpu::GpuContext, rows: usize) -> [u32; 3] {
        match self {
            RowKernel::Subgroup => subgroup_rows_grid(ctx, rows, SUBGROUP_ROWS_WG),
            _ => crate::gpu::grid_1d(ctx, rows as u32),
        }
    }

    /// The kernels this adapter runs, for tests that check each.
    #[cfg(test)]
    pub(crate) fn available(ctx: &crate::gpu::GpuContext) -> Vec<Self> {
        let mut k = vec![RowKernel::Workgroup];
        if ctx.has_subgroups() {
            k.push(RowKernel::Subgroup);
        }
        k
    }
}

/// The grid for `rows` rows, one per subgroup, in workgroups of `wg` invocations: enough
/// at the largest subgroup size the adapter may pick (surplus subgroups write nothing).
pub(crate) fn subgroup_rows_grid(ctx: &crate::gpu::GpuContext, rows: usize, wg: u32) -> [u32; 3] {
    let sg = ctx.info.subgroup_max_size.clamp(1, wg);
    crate::gpu::grid_1d(ctx, (rows as u32).div_ceil(wg / sg))
}

/// Workgroup sum and max over 256 invocations (`shaders/reduce.wgsl`), a part that
/// reduction kernels put before their own file.
pub(crate) fn reduce_shader() -> &'static str {
    include_str!("../../shaders/reduce.wgsl")
}

/// Moments of rows a kernel keeps in workgroup memory (`shaders/wg_rows.wgsl`), after
/// [`reduce_shader`].
pub(crate) fn wg_rows_shader() -> &'static str {
    include_str!("../../shaders/wg_rows.wgsl")
}

/// Every shader variant the ops can create; a test validates each one with naga.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    v.extend(elementwise::shader_variants());
    v.extend(matmul::shader_variants());
    v.extend(mlp_rows::shader_variants());
    v.extend(attn_rows::shader_variants());
    v.extend(conv2d::shader_variants());
    v.extend(conv_transpose::shader_variants());
    v.extend(layer_norm::shader_variants());
    v.extend(group_norm::shader_variants());
    v.extend(softmax::shader_variants());
    v.extend(cosine::shader_variants());
    v.extend(rope::shader_variants());
    v.extend(attention::shader_variants());
    v.extend(resize::shader_variants());
    v.extend(mask_hide::shader_variants());
    v.extend(sinkhorn::shader_variants());
    v.extend(barycentric::shader_variants());
    v.extend(layout::shader_variants());
    v.extend(soft_union::shader_variants());
    v.extend(deform_attn::shader_variants());
    v.extend(seg_map::shader_variants());
    v.extend(d2nt::shader_variants());
    v.extend(preprocess::shader_variants());
    v.extend(tokens::shader_variants());
    v
}

#[cfg(test)]
mod tests {
    /// Every f16 bit pattern through `read4_f16_words.wgsl`'s decode, against `half`'s
    /// conversion: bit for bit (signed zeros and subnormals included), NaN for NaN.
    #[test]
    fn f16_words_decode_every_f16_exactly() {
        use crate::gpu::{Bind, PlanBuilder, ShaderSource};
        use crate::tensor::{DType, HostTensor};
        const KERNEL: &str = "
@group(0) @binding(0) var<storage, read> x: array<V4>;
@group(0) @binding(1) var<storage, read_write> y: array<vec4<f32>>;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) g: vec3<u32>) {
    y[g.x] = widen4(x[g.x]);
}";
        let want: Vec<f32> = (0..=u16::MAX)
            .map(|b| half::f16::from_bits(b).to_f32())
            .collect();
        let mut pb = PlanBuilder::new(crate::testing::gpu());
        let x = pb.input("x", &[want.len()], DType::F16);
        let y = pb.temp("y", &[want.len()], DType::F32);
        let src = ShaderSource::new(
            "f16_words_test",
            "main",
            &[super::reads::Reads::F16Words.part().unwrap(), KERNEL],
        );
        let groups = [(want.len() / 4 / 64) as u32, 1, 1];
        pb.dispatch("decode", src, vec![Bind::Read(x), Bind::Write(y)], groups)
            .unwrap();
        pb.keep(y);
        let plan = pb.finish().unwrap();
        let input = HostTensor::new(&[want.len()], want.clone());
        let got = crate::testing::run_plan(&plan, &[(x, &input)], y);
        for (bits, (g, w)) in got.data.iter().zip(&want).enumerate() {
            let same = if w.is_nan() {
                g.is_nan()
            } else {
                g.to_bits() == w.to_bits()
            };
            assert!(same, "f16 bits {bits:#06x}: decoded {g:e}, want {w:e}");
        }
    }

    #[test]
    fn every_shader_variant_validates_with_naga() {
        let variants = super::shader_variants();
        assert!(!variants.is_empty());
        for v in &variants {
            if let Err(e) = v.validate() {
                panic!("{e}");
            }
        }
        eprintln!("{} shader variants validated", variants.len());
    }

    #[test]
    fn every_file_in_shaders_is_part_of_a_validated_variant() {
        let rendered: Vec<String> = super::shader_variants()
            .iter()
            .map(|v| v.render())
            .collect();
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
        let mut files = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "wgsl") {
                let text = std::fs::read_to_string(&path).unwrap();
                assert!(
                    rendered.iter().any(|r| r.contains(&text)),
                    "{} is in no variant",
                    path.display()
                );
                files += 1;
            }
        }
        assert!(files >= 12, "found only {files} shaders in {dir}");
    }
}
