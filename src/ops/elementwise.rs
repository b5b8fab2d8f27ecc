//! Elementwise ops: GELU, sigmoid, SiLU, scale and cast on one tensor; add, multiply and
//! the SiLU-gated product (SwiGLU) on two. Math in f32.
//!
//! - unary: `x` any shape → `y` same shape, dtype chosen by the caller.
//! - binary: `a` any shape, `b` of a trailing sub-shape of `a` (repeated over the leading
//!   dims, e.g. a bias row) → `y` of `a`'s shape and dtype.
//! - Four elements an invocation ([`Reads`], `shaders/elementwise_vec4.wgsl`) where `a`
//!   and `b` share a dtype, both lengths divide by 4 and every tensor starts 16-byte
//!   aligned; else one (`elementwise_scalar.wgsl`).

use super::activation::{gelu, sigmoid, silu};
use super::reads::Reads;
use crate::error::{shape_err, Result};
use crate::gpu::{grid_1d, Bind, PlanBuilder, ShaderSource, TensorId, WG_1D};
use crate::tensor::{numel, DType, HostTensor};

const SHADER: &str = include_str!("../../shaders/elementwise.wgsl");
const SCALAR: &str = include_str!("../../shaders/elementwise_scalar.wgsl");
const VEC4: &str = include_str!("../../shaders/elementwise_vec4.wgsl");

/// One-input ops.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    /// Change of dtype only.
    Cast,
    Gelu,
    Sigmoid,
    Silu,
    /// x * s.
    Scale(f32),
    /// 1 - x: the cosine cost of OT.
    OneMinus,
    /// 1 where sigmoid(x) < 0.5, else 0: the keys a Mask2Former layer hides, from the
    /// previous mask logits.
    SigmoidBelowHalf,
}

/// Two-input ops; `b` repeats over `a`'s leading dims.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binary {
    Add,
    Mul,
    /// silu(a) * b: the gate of EVA02's SwiGLU MLP.
    SwiGlu,
}

/// `THEN` and the scale factor of a kernel that applies `then` (if any) to its output
/// with common.wgsl's `unary_op`: resize and cosine.
pub(crate) fn define_then(src: ShaderSource, then: Option<Unary>) -> ShaderSource {
    src.u32("THEN", then.map_or(0, Unary::code))
}

/// The scale word of such a kernel's params: `Scale`'s factor, else 1.
pub(crate) fn then_scale(then: Option<Unary>) -> u32 {
    match then {
        Some(Unary::Scale(s)) => s.to_bits(),
        _ => 1f32.to_bits(),
    }
}

/// Output ops worth validating on such a kernel: none, and those the model applies.
pub(crate) fn then_variants() -> [Option<Unary>; 3] {
    [None, Some(Unary::OneMinus), Some(Unary::SigmoidBelowHalf)]
}

/// The CPU reference of `then` on `x`.
pub(crate) fn then_ref(x: HostTensor, then: Option<Unary>) -> HostTensor {
    match then {
        Some(op) => unary_ref(&x, op),
        None => x,
    }
}

impl Unary {
    fn code(self) -> u32 {
        match self {
            Unary::Cast => 0,
            Unary::Gelu => 1,
            Unary::Sigmoid => 2,
            Unary::Silu => 3,
            Unary::Scale(_) => 4,
            Unary::OneMinus => 5,
            Unary::SigmoidBelowHalf => 6,
        }
    }

    /// CPU reference of one element.
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Unary::Cast => x,
            Unary::Gelu => gelu(x),
            Unary::Sigmoid => sigmoid(x),
            Unary::Silu => silu(x),
            Unary::Scale(s) => x * s,
            Unary::OneMinus => 1.0 - x,
            Unary::SigmoidBelowHalf => f32::from(sigmoid(x) < 0.5),
        }
    }
}

impl Binary {
    fn code(self) -> u32 {
        match self {
            Binary::Add => 16,
            Binary::Mul => 17,
            Binary::SwiGlu => 18,
        }
    }

    /// CPU reference of one element.
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            Binary::Add => a + b,
            Binary::Mul => a * b,
            Binary::SwiGlu => silu(a) * b,
        }
    }
}

/// `reads` four at a time only where `ta == tb`.
fn source(code: u32, ta: DType, tb: DType, ty: DType, reads: Reads) -> ShaderSource {
    match reads.part() {
        Some(part) => ShaderSource::new("elementwise", "main_vec4", &[SHADER, part, VEC4]),
        None => ShaderSource::new("elementwise", "main", &[SHADER, SCALAR]),
    }
    .u32("OP", code)
    .alias("TA", ta.wgsl())
    .alias("T", ta.wgsl()) // the read4 part's element type
    .alias("TB", tb.wgsl())
    .alias("TY", ty.wgsl())
}

/// Every variant the ops below can create, for shader validation.
pub fn shader_variants() -> Vec<ShaderSource> {
    let mut v = Vec::new();
    for code in [0, 1, 2, 3, 4, 5, 6, 16, 17, 18] {
        for (ta, ty) in [
            (DType::F16, DType::F16),
            (DType::F16, DType::F32),
            (DType::F32, DType::F16),
            (DType::F32, DType::F32),
        ] {
            for &r in Reads::choices(ta) {
                v.push(source(code, ta, ta, ty, r));
            }
        }
    }
    // Mixed operands of the decoder's f32 steps: f32 memory + an f16 embedding, and an
    // f16 lateral + an f32 upsampled memory.
    let add = Binary::Add.code();
    v.push(source(
        add,
        DType::F32,
        DType::F16,
        DType::F32,
        Reads::Single,
    ));
    v.push(source(
        add,
        DType::F16,
        DType::F32,
        DType::F16,
        Reads::Single,
    ));
    v
}

/// Records op `code` of `a` (and `b`, when binary: `nb` > 0) into `y`, `n` and `nb`
/// elements; four at a time where `a` and `b` share a dtype, `n` and `nb` divide by 4
/// and every tensor is aligned, unless `single`.
fn record(
    pb: &mut PlanBuilder,
    label: &str,
    code: u32,
    [a, b, y]: [TensorId; 3],
    (n, nb): (usize, usize),
    scale: f32,
    single: bool,
) -> Result<()> {
    let binary = nb > 0;
    let (ta, ty) = (pb.dtype(a), pb.dtype(y));
    let tb = if binary { pb.dtype(b) } else { ta };
    let reads = match binary {
        _ if single || ta != tb || !nb.is_multiple_of(4) => Reads::Single,
        true => Reads::pick(pb, ta, n, &[a, b, y]),
        false => Reads::pick(pb, ta, n, &[a, y]),
    };
    let per = if reads == Reads::Single { 1 } else { 4 };
    let src = source(code, ta, tb, ty, reads);
    let groups = grid_1d(pb.ctx(), ((n / per) as u32).div_ceil(WG_1D));
    let (x, y, z) = (
        Bind::Read(a),
        if binary { Bind::Read(b) } else { Bind::Unused },
        Bind::Write(y),
    );
    let params = Bind::Params(vec![n as u32, nb as u32, scale.to_bits()]);
    pb.dispatch(label, src, vec![params, x, y, z], groups)
}

/// `y = op(x)`, with `y` of dtype `out`.
pub fn unary(b: &mut PlanBuilder, x: TensorId, op: Unary, out: DType) -> Result<TensorId> {
    unary_reading(b, x, op, out, false)
}

/// [`unary`]; `single`: one element an invocation whatever the shape.
fn unary_reading(
    b: &mut PlanBuilder,
    x: TensorId,
    op: Unary,
    out: DType,
    single: bool,
) -> Result<TensorId> {
    let shape = b.shape(x).to_vec();
    let n = numel(&shape);
    let label = format!("{op:?}({})", b.short(x));
    let y = b.temp(&label, &shape, out);
    let scale = if let Unary::Scale(s) = op { s } else { 1.0 };
    let ops = [x, x, y];
    record(b, &label, op.code(), ops, (n, 0), scale, single)?;
    Ok(y)
}

/// `y = op(a, b)`, `b` repeated over `a`'s leading dims.
pub fn binary(pb: &mut PlanBuilder, a: TensorId, b: TensorId, op: Binary) -> Result<TensorId> {
    binary_reading(pb, a, b, op, false)
}

/// [`binary`]; `single`: one element an invocation whatever the shapes.
fn binary_reading(
    pb: &mut PlanBuilder,
    a: TensorId,
    b: TensorId,
    op: Binary,
    single: bool,
) -> Result<TensorId> {
    let (sa, sb) = (pb.shape(a).to_vec(), pb.shape(b).to_vec());
    if sb.len() > sa.len() || sa[sa.len() - sb.len()..] != sb[..] || numel(&sb) == 0 {
        return Err(shape_err(
            "elementwise",
            format!("{op:?}: b {sb:?} is not a trailing sub-shape of a {sa:?}"),
        ));
    }
    let label = format!("{op:?}({}, {})", pb.short(a), pb.short(b));
    let y = pb.temp(&label, &sa, pb.dtype(a));
    let sizes = (numel(&sa), numel(&sb));
    record(pb, &label, op.code(), [a, b, y], sizes, 1.0, single)?;
    Ok(y)
}

/// CPU reference of [`unary`].
pub fn unary_ref(x: &HostTensor, op: Unary) -> HostTensor {
    HostTensor::new(&x.shape, x.data.iter().map(|&v| op.apply(v)).collect())
}

/// CPU reference of [`binary`].
pub fn binary_ref(a: &HostTensor, b: &HostTensor, op: Binary) -> HostTensor {
    let nb = b.numel();
    let data = a
        .data
        .iter()
        .enumerate()
        .map(|(i, &v)| op.apply(v, b.data[i % nb]))
        .collect();
    HostTensor::new(&a.shape, data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_close, gpu, run_plan, seed, Rng};

    // f16 output: one rounding of a value computed in f32, relative error <= 2^-11.
    const F16_REL: f64 = 1e-3;

    /// `op` on every read the shape allows: one element an invocation, and four where
    /// the length divides by 4.
    fn check_unary(op: Unary, shape: &[usize], out: DType, rng: &mut Rng) {
        let x = rng.tensor(shape, 3.0, DType::F16);
        let want = unary_ref(&x, op);
        for single in [false, true] {
            let mut b = PlanBuilder::new(gpu());
            let xi = b.input("x", shape, DType::F16);
            let y = unary_reading(&mut b, xi, op, out, single).unwrap();
            b.keep(y);
            let plan = b.finish().unwrap();
            let got = run_plan(&plan, &[(xi, &x)], y);
            let abs = 1e-3 * 3.0 * 6.0; // f16 rounding at the largest |y| (about 6 sigma * 3)
            let what = format!("{op:?} {shape:?} single {single}");
            assert_close(&what, &got, &want, F16_REL, abs);
        }
    }

    /// `op(a, b)` on every read the shapes allow, as [`check_unary`].
    fn check_binary(op: Binary, a: &HostTensor, b: &HostTensor, tb: DType, abs: f64) {
        let want = binary_ref(a, b, op);
        for single in [false, true] {
            let mut pb = PlanBuilder::new(gpu());
            let ai = pb.input("a", &a.shape, DType::F16);
            let bi = pb.input("b", &b.shape, tb);
            let y = binary_reading(&mut pb, ai, bi, op, single).unwrap();
            pb.keep(y);
            let plan = pb.finish().unwrap();
            let got = run_plan(&plan, &[(ai, a), (bi, b)], y);
            let what = format!("{op:?} {:?} {:?} {tb:?} single {single}", a.shape, b.shape);
            assert_close(&what, &got, &want, F16_REL, abs);
        }
    }

    #[test]
    fn unary_ops_match_reference_on_odd_lengths() {
        let mut rng = Rng::new(seed());
        for op in [
            Unary::Gelu,
            Unary::Sigmoid,
            Unary::Silu,
            Unary::Scale(0.125),
            Unary::Cast,
            Unary::OneMinus,
            Unary::SigmoidBelowHalf,
        ] {
            check_unary(op, &[1000, 37], DType::F16, &mut rng);
        }
        check_unary(Unary::Gelu, &[5], DType::F32, &mut rng);
    }

    #[test]
    fn swiglu_at_eva02_mlp_size() {
        // EVA02-B: 1025 tokens, hidden 2048.
        let mut rng = Rng::new(seed());
        let shape = [1025, 2048];
        let (a, g) = (
            rng.tensor(&shape, 2.0, DType::F16),
            rng.tensor(&shape, 2.0, DType::F16),
        );
        check_binary(Binary::SwiGlu, &a, &g, DType::F16, 0.1);
    }

    #[test]
    fn add_and_mul_broadcast_a_row() {
        let mut rng = Rng::new(seed());
        for op in [Binary::Add, Binary::Mul] {
            // An f32 row (read singly), and f16 rows of 28 (four at a time) and of 35.
            for (row, t) in [
                ([7, 5], DType::F32),
                ([7, 4], DType::F16),
                ([7, 5], DType::F16),
            ] {
                let a = rng.tensor(&[33, row[0], row[1]], 1.0, DType::F16);
                let r = rng.tensor(&row, 1.0, t);
                check_binary(op, &a, &r, t, 0.02);
            }
        }
    }

    #[test]
    fn mismatched_broadcast_is_an_error_naming_the_shapes() {
        let mut b = PlanBuilder::new(gpu());
        let a = b.input("a", &[4, 6], DType::F16);
        let c = b.input("c", &[4], DType::F16);
        let e = binary(&mut b, a, c, Binary::Add).unwrap_err().to_string();
        assert!(
            e.contains("elementwise") && e.contains("[4]") && e.contains("[4, 6]"),
            "{e}"
        );
    }
}
