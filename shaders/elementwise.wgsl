// Elementwise ops over flat arrays, f32 math: the op, shared by the two kernels that
// follow this file, elementwise_scalar.wgsl (one element an invocation) and
// elementwise_vec4.wgsl (four).
// Defines: OP (see ops/elementwise.rs), TA, TB, TY: element types of a, b, y.
// b repeats over a: y[i] = f(a[i], b[i % nb]).

struct Params {
    n: u32,      // elements of a and y
    nb: u32,     // elements of b (a divisor of n); 0 for unary ops
    scale: f32,  // OP_SCALE's factor
}

@group(0) @binding(0) var<uniform> p: Params;

// Unary ops (codes below 16) are common.wgsl's unary_op.
const OP_ADD: u32 = 16u;
const OP_MUL: u32 = 17u;
const OP_SWIGLU: u32 = 18u;

// y for a = x and b = v (v unused by unary ops).
fn apply(x: f32, v: f32) -> f32 {
    if (OP == OP_ADD) {
        return x + v;
    } else if (OP == OP_MUL) {
        return x * v;
    } else if (OP == OP_SWIGLU) {
        return silu(x) * v;
    }
    return unary_op(x, OP, p.scale);
}
