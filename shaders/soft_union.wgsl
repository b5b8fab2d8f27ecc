// OT-Drive's soft-union target masses nu from two score maps at one level, f32:
//   p_b = softmax_k(s_b / T) per pixel, for b in (rgb, sne)
//   l   = log(max(max(p_rgb, p_sne), 1e-8))
//   q   = softmax_k(l / T) per pixel;  mass_k = sum_pixels q
//   nu  = mass / (sum mass + 1e-8);  nu = (nu + 1e-6) / sum(nu + 1e-6)
// One workgroup of 256; invocation t owns pixels t, t + 256, ...; K <= MAX_K.
// Map b's score of pixel i, class c is s_b[at.z * b + at.x * i + at.y * c]: two [n, k]
// maps, or both in one [2k, n] (bound twice), class-major.

struct Params {
    n: u32,       // pixels
    k: u32,       // classes (text anchors)
    inv_t: f32,   // 1 / T_ot
    at: vec3<u32>,  // (pixel stride, class stride, offset of the second map)
}

const MAX_K: u32 = 8u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> s_rgb: array<f32>;       // [n, k], or both [2k, n]
@group(0) @binding(2) var<storage, read> s_sne: array<f32>;       // [n, k], or both [2k, n]
@group(0) @binding(3) var<storage, read_write> nu: array<f32>;    // [k]

var<workgroup> mass: array<f32, MAX_K>;

// Softmax over the k classes of pixel i of map s, class j.
fn class_softmax(s: ptr<function, array<f32, MAX_K>>, j: u32) -> f32 {
    var mx = -3.4e38;
    for (var c = 0u; c < p.k; c++) {
        mx = max(mx, (*s)[c]);
    }
    var sum = 0.0;
    for (var c = 0u; c < p.k; c++) {
        sum += exp((*s)[c] - mx);
    }
    return exp((*s)[j] - mx) / sum;
}

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_index) lid: u32) {
    var part: array<f32, MAX_K>;
    for (var i = lid; i < p.n; i += 256u) {
        var a: array<f32, MAX_K>;
        var b: array<f32, MAX_K>;
        for (var c = 0u; c < p.k; c++) {
            let e = p.at.x * i + p.at.y * c;
            a[c] = s_rgb[e] * p.inv_t;
            b[c] = s_sne[p.at.z + e] * p.inv_t;
        }
        var l: array<f32, MAX_K>;
        for (var c = 0u; c < p.k; c++) {
            let pm = max(class_softmax(&a, c), class_softmax(&b, c));
            l[c] = log(max(pm, 1e-8)) * p.inv_t;
        }
        for (var c = 0u; c < p.k; c++) {
            part[c] += class_softmax(&l, c);
        }
    }
    for (var c = 0u; c < p.k; c++) {
        let total = wg_sum(part[c], lid);
        if (lid == 0u) {
            mass[c] = total;
        }
    }
    if (lid == 0u) {
        var sum = 0.0;
        for (var c = 0u; c < p.k; c++) {
            sum += mass[c];
        }
        var sum2 = 0.0;
        for (var c = 0u; c < p.k; c++) {
            sum2 += mass[c] / (sum + 1e-8) + 1e-6;
        }
        for (var c = 0u; c < p.k; c++) {
            nu[c] = (mass[c] / (sum + 1e-8) + 1e-6) / sum2;
        }
    }
}
