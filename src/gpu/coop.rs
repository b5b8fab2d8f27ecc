//! Cooperative matrices (tensor cores from WGSL): which of the adapter's configurations
//! the GEMMs use, and the `OTDRIVE_COOP` switch.
//!
//! wgpu 30 exposes `Features::EXPERIMENTAL_COOPERATIVE_MATRIX` (VK_KHR_cooperative_matrix
//! on Vulkan, simdgroup matrices on Metal) with square 8x8 or 16x16 tiles. The GEMM core
//! (`shaders/gemm_coop.wgsl`) needs f16 x f16 -> f32 at one of those sizes, subgroup
//! builtins, and a fixed subgroup size (the workgroup is exactly four subgroups).

use super::shader::{ShaderSource, COOP_EXTENSION};
use crate::error::{Error, Result};

/// Environment variable: `off` forces the plain kernels, `on` requires the cooperative
/// path (an error naming the adapter where it has none), `auto` (the default) uses it
/// where the adapter offers it.
pub const COOP_ENV: &str = "OTDRIVE_COOP";

/// What `OTDRIVE_COOP` asks for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CoopMode {
    Off,
    Auto,
    On,
}

impl CoopMode {
    /// Reads `OTDRIVE_COOP`; anything but `off`, `auto`, `on` or unset is an error.
    pub fn from_env() -> Result<Self> {
        match std::env::var(COOP_ENV).ok().as_deref() {
            None | Some("") | Some("auto") => Ok(CoopMode::Auto),
            Some("off") => Ok(CoopMode::Off),
            Some("on") => Ok(CoopMode::On),
            Some(v) => Err(Error::Gpu(format!(
                "{COOP_ENV}={v:?}: expected `off`, `auto` or `on`"
            ))),
        }
    }
}

/// The tile the cooperative GEMM runs with on this adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct CoopShape {
    /// Edge of the square f16 x f16 -> f32 tile: 8 or 16.
    pub size: u32,
    /// The adapter's (fixed) subgroup size; a workgroup is four subgroups.
    pub subgroup: u32,
}

impl CoopShape {
    /// Enables the extension and declares what the cooperative kernels take: `CS` (the
    /// tile edge), `SG` (the subgroup size) and the tile types `CA`, `CB` (f16 operands)
    /// and `CC` (f32 accumulator).
    pub fn define(self, src: ShaderSource) -> ShaderSource {
        let t = |role: &str, ty: &str| format!("coop_mat{0}x{0}<{ty}, {role}>", self.size);
        src.enable(COOP_EXTENSION)
            .u32("CS", self.size)
            .u32("SG", self.subgroup)
            .alias("CA", &t("A", "f16"))
            .alias("CB", &t("B", "f16"))
            .alias("CC", &t("C", "f32"))
    }
}

/// `coop MxNxK ab->cr` for one configuration, as `otdrive info` prints it.
pub fn describe(p: &wgpu::CooperativeMatrixProperties) -> String {
    let t = |t: wgpu::CooperativeScalarType| match t {
        wgpu::CooperativeScalarType::F32 => "f32",
        wgpu::CooperativeScalarType::F16 => "f16",
        wgpu::CooperativeScalarType::I32 => "i32",
        wgpu::CooperativeScalarType::U32 => "u32",
    };
    format!(
        "coop {}x{}x{} {}->{}",
        p.m_size,
        p.n_size,
        p.k_size,
        t(p.ab_type),
        t(p.cr_type)
    )
}

/// The shape the GEMMs use among `configs`, or why none fits: square 16 preferred over
/// 8, f16 operands, f32 accumulators, and a fixed subgroup size with subgroups enabled.
pub fn choose(
    configs: &[wgpu::CooperativeMatrixProperties],
    subgroups: bool,
    subgroup_sizes: (u32, u32),
) -> std::result::Result<CoopShape, String> {
    if configs.is_empty() {
        return Err("it offers no cooperative-matrix configuration".into());
    }
    let size = [16, 8]
        .into_iter()
        .find(|&s| {
            configs.iter().any(|p| {
                p.m_size == s
                    && p.n_size == s
                    && p.k_size == s
                    && p.ab_type == wgpu::CooperativeScalarType::F16
                    && p.cr_type == wgpu::CooperativeScalarType::F32
            })
        })
        .ok_or_else(|| {
            let all: Vec<String> = configs.iter().map(describe).collect();
            format!(
                "none of its configurations [{}] is 8x8x8 or 16x16x16 f16->f32",
                all.join(", ")
            )
        })?;
    if !subgroups {
        return Err("it has no subgroup builtins (SUBGROUP)".into());
    }
    let (lo, hi) = subgroup_sizes;
    if lo != hi || lo == 0 {
        return Err(format!(
            "its subgroup size varies ({lo}..{hi}); the cooperative GEMM needs a fixed one"
        ));
    }
    Ok(CoopShape { size, subgroup: lo })
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::CooperativeScalarType::{F16, F32};

    fn cfg(
        s: u32,
        ab: wgpu::CooperativeScalarType,
        cr: wgpu::CooperativeScalarType,
    ) -> wgpu::CooperativeMatrixProperties {
        wgpu::CooperativeMatrixProperties {
            m_size: s,
            n_size: s,
            k_size: s,
            ab_type: ab,
            cr_type: cr,
            saturating_accumulation: false,
        }
    }

    #[test]
    fn an_adapter_with_usable_cooperative_matrices_gets_the_cooperative_path() {
        // On Mesa 26's lavapipe (8x8x8 f16->f32, subgroup 8) this is the cooperative
        // path; on Mesa 22's, which offers none, the plain one. OTDRIVE_COOP=off is the
        // only way to turn an adapter that has them back to plain.
        let ctx = crate::testing::gpu();
        let usable = choose(
            &ctx.coop_configs,
            ctx.has_subgroups(),
            (ctx.info.subgroup_min_size, ctx.info.subgroup_max_size),
        );
        eprintln!("{}: {}", ctx.info.name, ctx.coop_reason);
        match CoopMode::from_env().unwrap() {
            CoopMode::Off => assert_eq!(ctx.coop, None),
            _ => assert_eq!(ctx.coop, usable.ok(), "{}", ctx.coop_reason),
        }
    }

    #[test]
    fn picks_16_over_8_and_needs_f32_accumulators_and_a_fixed_subgroup() {
        let lavapipe = [cfg(8, F16, F16), cfg(8, F16, F32)];
        assert_eq!(
            choose(&lavapipe, true, (8, 8)),
            Ok(CoopShape {
                size: 8,
                subgroup: 8
            })
        );
        let nvidia = [cfg(16, F16, F16), cfg(16, F16, F32), cfg(8, F16, F32)];
        assert_eq!(
            choose(&nvidia, true, (32, 32)),
            Ok(CoopShape {
                size: 16,
                subgroup: 32
            })
        );
        let e = choose(&[cfg(8, F16, F16)], true, (8, 8)).unwrap_err();
        assert!(e.contains("coop 8x8x8 f16->f16"), "{e}");
        assert!(choose(&lavapipe, false, (8, 8))
            .unwrap_err()
            .contains("SUBGROUP"));
        assert!(choose(&lavapipe, true, (32, 64))
            .unwrap_err()
            .contains("varies"));
        assert!(choose(&[], true, (8, 8))
            .unwrap_err()
            .contains("no cooperative"));
    }
}
