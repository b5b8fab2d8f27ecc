// Barycentric projection of row-normalised transport plans onto the target features,
// averaged over the plans given (OT-Drive fuses two with weight 0.5 each):
// y[c, i] (or y[i, c]) = (1 / P) sum_p sum_j plan_p[i, j] t[j, c].
// One invocation per output element. Defines: TWO_PLANS, OUT_CHW: bool; T (t), TY (y).

struct Params {
    n: u32,  // rows of the plans (pixels)
    m: u32,  // target atoms
    c: u32,  // feature width
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> plan_a: array<f32>;  // [n, m]
@group(0) @binding(2) var<storage, read> plan_b: array<f32>;  // [n, m]
@group(0) @binding(3) var<storage, read> t: array<T>;         // [m, c]
@group(0) @binding(4) var<storage, read_write> y: array<TY>;  // [c, n] if OUT_CHW, else [n, c]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) lid: u32) {
    let e = flat_group(wid, nwg) * 256u + lid;
    if (e >= p.n * p.c) {
        return;
    }
    var i = e / p.c;
    var ch = e % p.c;
    if (OUT_CHW) {
        i = e % p.n;
        ch = e / p.n;
    }
    var acc = 0.0;
    for (var j = 0u; j < p.m; j++) {
        var w = plan_a[i * p.m + j];
        if (TWO_PLANS) {
            w = 0.5 * (w + plan_b[i * p.m + j]);
        }
        acc += w * f32(t[j * p.c + ch]);
    }
    y[e] = TY(acc);
}
