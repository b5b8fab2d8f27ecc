// Elementwise ops over flat arrays, f32 math.
// Defines: OP (see ops/elementwise.rs), TA, TB, TY: element types of a, b, y.
// b repeats over a: y[i] = f(a[i], b[i % nb]).

struct Params {
    n: u32,      // elements of a and y
    nb: u32,     // elements of b (a divisor of n); 0 for unary ops
    scale: f32,  // OP_SCALE's factor
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<TA>;        // [n]
@group(0) @binding(2) var<storage, read> b: array<TB>;        // [nb]
@group(0) @binding(3) var<storage, read_write> y: array<TY>;  // [n]

// Unary ops (codes below 16) are common.wgsl's unary_op.
const OP_ADD: u32 = 16u;
const OP_MUL: u32 = 17u;
const OP_SWIGLU: u32 = 18u;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.n) {
        return;
    }
    let x = f32(a[i]);
    var r = unary_op(x, OP, p.scale);
    if (OP >= OP_ADD) {
        let v = f32(b[i % p.nb]);
        if (OP == OP_ADD) {
            r = x + v;
        } else if (OP == OP_MUL) {
            r = x * v;
        } else {
            r = silu(x) * v;
        }
    }
    y[i] = TY(r);
}
