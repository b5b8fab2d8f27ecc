//! WGSL sources and their variants.
//!
//! A kernel is one file in `shaders/`, optionally preceded by shared parts (the common
//! prelude, the GEMM core). Variants come from a small define step: constant and alias
//! declarations written ahead of the file, so no shader is ever copied to change a number.

use crate::error::{Error, Result};

/// Activation helpers, `erf`, dispatch-grid helpers; prepended to every kernel.
pub const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// The WGSL extension of cooperative-matrix kernels.
pub const COOP_EXTENSION: &str = "wgpu_cooperative_matrix";

/// One shader variant: its parts, its defines and its entry point.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct ShaderSource {
    /// Kernel name used in labels and errors (the file stem).
    pub name: &'static str,
    /// Entry point to run.
    pub entry: &'static str,
    parts: Vec<&'static str>,
    defines: Vec<String>,
    /// WGSL extensions beyond f16 (`wgpu_cooperative_matrix`).
    enables: Vec<&'static str>,
}

impl ShaderSource {
    /// A kernel made of `parts` (each a whole WGSL file), in order, after the common prelude.
    pub fn new(name: &'static str, entry: &'static str, parts: &[&'static str]) -> Self {
        ShaderSource {
            name,
            entry,
            parts: parts.to_vec(),
            defines: Vec::new(),
            enables: Vec::new(),
        }
    }

    /// Appends `part` (a whole WGSL file) after the parts so far: a piece a variant
    /// chooses between (matmul's epilogue with or without RoPE).
    pub fn part(mut self, part: &'static str) -> Self {
        self.parts.push(part);
        self
    }

    /// Adds `enable NAME;` ahead of everything else.
    pub fn enable(mut self, name: &'static str) -> Self {
        self.enables.push(name);
        self
    }

    /// Whether the kernel runs on cooperative matrices (the path the plan reports).
    pub fn is_coop(&self) -> bool {
        self.enables.contains(&COOP_EXTENSION)
    }

    /// Declares `const NAME: u32 = value;`.
    pub fn u32(mut self, name: &str, value: u32) -> Self {
        self.defines.push(format!("const {name}: u32 = {value}u;"));
        self
    }

    /// Declares `const NAME: bool = value;`.
    pub fn bool(mut self, name: &str, value: bool) -> Self {
        self.defines.push(format!("const {name}: bool = {value};"));
        self
    }

    /// Declares `alias NAME = ty;` (used for element types: `alias T = f16;`).
    pub fn alias(mut self, name: &str, ty: &str) -> Self {
        self.defines.push(format!("alias {name} = {ty};"));
        self
    }

    /// The full WGSL text handed to the compiler.
    pub fn render(&self) -> String {
        let mut s = String::from("enable f16;\n");
        for e in &self.enables {
            s += &format!("enable {e};\n");
        }
        for d in &self.defines {
            s += d;
            s.push('\n');
        }
        s += COMMON;
        for p in &self.parts {
            s.push('\n');
            s += p;
        }
        s
    }

    /// Parses and validates the rendered source with naga, with f16 and subgroups enabled.
    pub fn validate(&self) -> Result<()> {
        let text = self.render();
        let module = naga::front::wgsl::parse_str(&text).map_err(|e| Error::Shader {
            name: self.name.into(),
            message: e.emit_to_string(&text),
        })?;
        let caps = naga::valid::Capabilities::SHADER_FLOAT16
            | naga::valid::Capabilities::SUBGROUP
            | naga::valid::Capabilities::COOPERATIVE_MATRIX;
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
            .validate(&module)
            .map_err(|e| Error::Shader {
                name: self.name.into(),
                message: e.emit_to_string(&text),
            })?;
        if !module.entry_points.iter().any(|e| e.name == self.entry) {
            return Err(Error::Shader {
                name: self.name.into(),
                message: format!("no entry point `{}`", self.entry),
            });
        }
        Ok(())
    }
}
