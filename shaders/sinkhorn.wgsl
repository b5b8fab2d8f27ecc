// Sinkhorn in the log domain, reproducing the reference's scaling form exactly:
//   u = mu / (K v + delta),  v = nu / (K^T u + delta),  K = exp(-C / eps),
// as f = log u, g = log v, where log(K v + delta) is a logsumexp with the extra term
// log(delta) (dropped when delta = 0). Stops after max_iter iterations, or when
// sum_i |u_i - u_prev_i| < thresh, tested here on the GPU. mu is uniform (1/N).
// Then plan[i, j] = pi_ij / (sum_j pi_ij + plan_delta), pi_ij = exp(f_i + g_j - C_ij / eps).
// One workgroup of 256 invocations a problem (workgroup b solves problem b of a batch
// sharing nu); invocation t owns rows t, t + 256, ...; M <= MAX_M.

struct Params {
    n: u32,
    m: u32,
    max_iter: u32,
    init_ones: u32,   // 0: v = 0 (the reference's init), 1: v = 1 (POT's)
    inv_eps: f32,
    log_mu: f32,      // log(1 / N)
    log_delta: f32,   // log(delta); ignored when has_delta = 0
    has_delta: u32,
    thresh: f32,
    plan_delta: f32,
}

const MAX_M: u32 = 8u;
const NEG: f32 = -3.0e38; // stands for log(0)

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> cost: array<f32>;        // [batch, n, m]
@group(0) @binding(2) var<storage, read> nu: array<f32>;          // [m]
@group(0) @binding(3) var<storage, read_write> state: array<f32>; // [batch, n + m + 1]: f, g, iterations
@group(0) @binding(4) var<storage, read_write> plan: array<f32>;  // [batch, n, m], row-normalised

var<workgroup> g: array<f32, MAX_M>;
var<workgroup> stop: u32;
var<private> cb: u32; // this problem's first element of cost and plan
var<private> sb: u32; // and of state

// log(sum_k exp(x_k) [+ delta]) given the running max `mx` and sum `s` of exp(x_k - mx).
fn close_lse(mx: f32, s: f32) -> f32 {
    if (p.has_delta == 0u) {
        return mx + log(s);
    }
    let top = max(mx, p.log_delta);
    return top + log(s * exp(mx - top) + exp(p.log_delta - top));
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let n = p.n;
    let m = p.m;
    cb = wid.x * n * m;
    sb = wid.x * (n + m + 1u);
    for (var i = lid; i < n; i += 256u) {
        state[sb + i] = NEG; // u = 0 before the first iteration, as u1 in the reference
    }
    if (lid < m) {
        g[lid] = select(NEG, 0.0, p.init_ones == 1u);
    }
    workgroupBarrier();
    var iters = 0u;
    for (var it = 0u; it < p.max_iter; it++) {
        // u = mu / (K v + delta), and this invocation's part of sum |u - u_prev|.
        var err = 0.0;
        for (var i = lid; i < n; i += 256u) {
            var mx = NEG;
            for (var j = 0u; j < m; j++) {
                mx = max(mx, g[j] - cost[cb + i * m + j] * p.inv_eps);
            }
            var s = 0.0;
            for (var j = 0u; j < m; j++) {
                s += exp(g[j] - cost[cb + i * m + j] * p.inv_eps - mx);
            }
            let f_new = p.log_mu - close_lse(mx, s);
            err += abs(exp(f_new) - exp(state[sb + i]));
            state[sb + i] = f_new;
        }
        // v = nu / (K^T u + delta), one column at a time.
        for (var j = 0u; j < m; j++) {
            var mx = NEG;
            for (var i = lid; i < n; i += 256u) {
                mx = max(mx, state[sb + i] - cost[cb + i * m + j] * p.inv_eps);
            }
            mx = wg_max(mx, lid);
            var s = 0.0;
            for (var i = lid; i < n; i += 256u) {
                s += exp(state[sb + i] - cost[cb + i * m + j] * p.inv_eps - mx);
            }
            s = wg_sum(s, lid);
            if (lid == 0u) {
                g[j] = log(nu[j]) - close_lse(mx, s);
            }
        }
        err = wg_sum(err, lid);
        iters = it + 1u;
        if (lid == 0u) {
            stop = select(0u, 1u, err < p.thresh);
        }
        if (workgroupUniformLoad(&stop) == 1u) {
            break;
        }
    }
    workgroupBarrier();
    for (var i = lid; i < n; i += 256u) {
        var row = 0.0;
        for (var j = 0u; j < m; j++) {
            row += exp(state[sb + i] + g[j] - cost[cb + i * m + j] * p.inv_eps);
        }
        for (var j = 0u; j < m; j++) {
            plan[cb + i * m + j] = exp(state[sb + i] + g[j] - cost[cb + i * m + j] * p.inv_eps) / (row + p.plan_delta);
        }
    }
    if (lid < m) {
        state[sb + n + lid] = g[lid];
    }
    if (lid == 0u) {
        state[sb + n + m] = f32(iters);
    }
}
