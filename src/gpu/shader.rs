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

/// `text` with the declarations of the read-only storage bindings `slots` (of group 0)
/// turned into module-private one-element arrays:
/// `@group(0) @binding(3) var<storage, read> bias: array<TB>;` becomes
/// `var<private> bias: array<TB, 1>;`. A variant's references to an input it never
/// reads (behind a `const` that is false) still compile, and the slot needs no buffer.
/// A slot may be declared nowhere (a gap a variant leaves); one declared twice, or
/// other than on a line of its own, is an error.
pub fn unbind(text: &str, slots: &[usize]) -> std::result::Result<String, String> {
    if slots.is_empty() {
        return Ok(text.to_string());
    }
    let mut found = vec![0usize; slots.len()];
    let mut out = String::with_capacity(text.len());
    let prefixes: Vec<String> = slots
        .iter()
        .map(|s| format!("@group(0) @binding({s}) var<storage, read> "))
        .collect();
    for line in text.split_inclusive('\n') {
        let Some(k) = prefixes.iter().position(|p| line.starts_with(p.as_str())) else {
            out += line;
            continue;
        };
        // `NAME: array<TYPE>` up to the `;`, then any comment.
        let rest = &line[prefixes[k].len()..];
        let (decl, tail) = rest
            .split_once(';')
            .ok_or_else(|| format!("binding {} is not declared on one line", slots[k]))?;
        let Some(array) = decl.trim_end().strip_suffix('>') else {
            return Err(format!("binding {} is not an array: `{decl}`", slots[k]));
        };
        out += &format!("var<private> {array}, 1>;{tail}");
        found[k] += 1;
    }
    match slots.iter().zip(&found).find(|(_, &n)| n > 1) {
        Some((s, n)) => Err(format!("binding {s} is declared {n} times")),
        None => Ok(out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KERNEL: &str = "\
@group(0) @binding(0) var<storage, read_write> y: array<f32>;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;  // [n / 4]
@group(0) @binding(2) var<storage, read> bias: array<f32>;  // [n]
const HAS_BIAS: bool = false;
@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) g: vec3<u32>) {
    var v = x[g.x / 4u][g.x % 4u];
    if (HAS_BIAS) {
        v += bias[g.x];
    }
    y[g.x] = v;
}
";

    #[test]
    fn an_unbound_slot_becomes_a_private_array_and_the_kernel_still_validates() {
        let text = unbind(KERNEL, &[2]).unwrap();
        assert!(text.contains("\nvar<private> bias: array<f32, 1>;  // [n]\n"));
        assert!(!text.contains("@binding(2)"));
        // The other declarations, a vec4 array among them, are untouched.
        assert_eq!(text.lines().count(), KERNEL.lines().count());
        assert!(text.contains("@binding(1) var<storage, read> x: array<vec4<f32>>;"));
        let module = naga::front::wgsl::parse_str(&text).unwrap();
        naga::valid::Validator::new(Default::default(), Default::default())
            .validate(&module)
            .unwrap();
        // A nested element type keeps its closing brackets.
        let vec4 = unbind(KERNEL, &[1]).unwrap();
        assert!(vec4.contains("var<private> x: array<vec4<f32>, 1>;  // [n / 4]"));
    }

    #[test]
    fn unbinding_leaves_undeclared_slots_and_refuses_what_it_cannot_rewrite() {
        // Slot 7 is declared nowhere: a gap a variant leaves, nothing to rewrite.
        assert_eq!(unbind(KERNEL, &[7]).unwrap(), KERNEL);
        assert_eq!(unbind(KERNEL, &[]).unwrap(), KERNEL);
        let twice = format!("{KERNEL}@group(0) @binding(2) var<storage, read> b2: array<f32>;\n");
        assert!(unbind(&twice, &[2])
            .unwrap_err()
            .contains("declared 2 times"));
        let scalar = "@group(0) @binding(3) var<storage, read> s: f32;\n";
        assert!(unbind(scalar, &[3]).unwrap_err().contains("not an array"));
        let split = "@group(0) @binding(3) var<storage, read> s:\n    array<f32>;\n";
        assert!(unbind(split, &[3]).unwrap_err().contains("one line"));
    }
}
