// elementwise.wgsl's op, one element an invocation: any length, any alignment.

@group(0) @binding(1) var<storage, read> a: array<TA>;        // [n]
@group(0) @binding(2) var<storage, read> b: array<TB>;        // [nb]
@group(0) @binding(3) var<storage, read_write> y: array<TY>;  // [n]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.n) {
        return;
    }
    var v = 0.0;
    if (OP >= OP_ADD) {
        v = f32(b[i % p.nb]);
    }
    y[i] = TY(apply(f32(a[i]), v));
}
