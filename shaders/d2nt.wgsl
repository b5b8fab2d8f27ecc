// D2NT (Feng et al., depth-to-normal translator), f32. Pixel coordinates are 1-based:
// u = col + 1 - u0, v = row + 1 - v0. Borders follow OpenCV's REFLECT_101.
//   n = normalise(Gu fx, Gv fy, -(Z + v Gv + u Gu))     (|n| + 1e-8)
// basic: Gu, Gv central differences / 2.
// DAG (v2): one-sided differences weighted by a soft minimum of the neighbours'
//   1-D Laplacians |grad_left - grad_right|, snapped to one side past a ratio of e.
// MRF (v3): each pixel takes the normal of the neighbour (left, right, up, down, self,
//   first minimum) with the smallest |4-neighbour Laplacian| of the depth; neighbours
//   with missing depth are not candidates.
// Depth <= 0 or NaN is missing: it counts as 0 in its neighbours' differences (as the
// reference sees ORFD's zeros) and its own normal is the zero vector.
// Output: the normal branch's input, (n + 1) / 2 with tensor channel c = n[2 - c] (the
// PNG channel order as OpenCV loads it).
// Defines: DAG (bool), ENCODE (bool: write the encoded map, else raw n for the MRF pass).

struct Params {
    h: u32,
    w: u32,
    fx: f32,
    fy: f32,
    u0: f32,
    v0: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> depth: array<f32>;          // [h, w]
@group(0) @binding(2) var<storage, read_write> out: array<f32>;      // [3, h, w]

fn reflect101(i: i32, n: i32) -> i32 {
    if (n == 1) {
        return 0;
    }
    var j = i;
    if (j < 0) {
        j = -j;
    }
    if (j >= n) {
        j = 2 * n - 2 - j;
    }
    return j;
}

fn valid(z: f32) -> bool {
    return z > 0.0;  // false for NaN too
}

// Depth at (row, col) with REFLECT_101 borders; missing values read 0.
fn z_at(row: i32, col: i32) -> f32 {
    let r = reflect101(row, i32(p.h));
    let c = reflect101(col, i32(p.w));
    let z = depth[u32(r) * p.w + u32(c)];
    return select(0.0, z, valid(z));
}

// 1-D Laplacian |grad_l - grad_r| at (row, col) along (dr, dc), each gradient evaluated
// with its own reflected neighbours, as cv2.filter2D computes each map.
fn lap1(row: i32, col: i32, dr: i32, dc: i32) -> f32 {
    let zm = z_at(row - dr, col - dc);
    let z = z_at(row, col);
    let zp = z_at(row + dr, col + dc);
    return abs((z - zm) - (zp - z));
}

// Soft-minimum weights of the backward and forward differences at (row, col) along
// (dr, dc): lap_pow of the previous and next pixel, 0 beyond the map (not reflected).
fn dag_weights(row: i32, col: i32, dr: i32, dc: i32, n: i32, i: i32) -> vec2<f32> {
    let eps = 1e-8;
    var pm = 0.0;
    var pp = 0.0;
    if (i > 0) {
        pm = exp(-lap1(row - dr, col - dc, dr, dc));
    }
    if (i < n - 1) {
        pp = exp(-lap1(row + dr, col + dc, dr, dc));
    }
    var l1 = (pm + eps * 0.5) / (eps + pm + pp);
    var l2 = (pp + eps * 0.5) / (eps + pm + pp);
    let t = 2.718281828459045;
    // The reference's four in-place assignments, in order.
    if (l1 / (l2 + eps) > t) { l1 = 1.0; }
    if (l1 / (l2 + eps) > t) { l2 = 0.0; }
    if (l2 / (l1 + eps) > t) { l1 = 0.0; }
    if (l2 / (l1 + eps) > t) { l2 = 1.0; }
    return vec2<f32>(l1, l2);
}

fn normal_at(row: i32, col: i32) -> vec3<f32> {
    let z = z_at(row, col);
    var gu: f32;
    var gv: f32;
    if (DAG) {
        let wu = dag_weights(row, col, 0, 1, i32(p.w), col);
        let wv = dag_weights(row, col, 1, 0, i32(p.h), row);
        gu = wu.x * (z - z_at(row, col - 1)) + wu.y * (z_at(row, col + 1) - z);
        gv = wv.x * (z - z_at(row - 1, col)) + wv.y * (z_at(row + 1, col) - z);
    } else {
        gu = (z_at(row, col + 1) - z_at(row, col - 1)) / 2.0;
        gv = (z_at(row + 1, col) - z_at(row - 1, col)) / 2.0;
    }
    let u = f32(col + 1) - p.u0;
    let v = f32(row + 1) - p.v0;
    let n = vec3<f32>(gu * p.fx, gv * p.fy, -(z + v * gv + u * gu));
    return n / (length(n) + 1e-8);
}

fn store(i: u32, n: vec3<f32>, missing: bool) {
    let hw = p.h * p.w;
    let m = select(n, vec3<f32>(0.0), missing);
    if (ENCODE) {
        out[i] = (m.z + 1.0) * 0.5;
        out[hw + i] = (m.y + 1.0) * 0.5;
        out[2u * hw + i] = (m.x + 1.0) * 0.5;
    } else {
        out[i] = m.x;
        out[hw + i] = m.y;
        out[2u * hw + i] = m.z;
    }
}

@compute @workgroup_size(256)
fn normals(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.h * p.w) {
        return;
    }
    let row = i32(i / p.w);
    let col = i32(i % p.w);
    store(i, normal_at(row, col), !valid(depth[i]));
}

// MRF pass: reads the raw normals of the `normals` pass (bound as `raw`).
@group(0) @binding(3) var<storage, read> raw: array<f32>;           // [3, h, w]

fn lap4(row: i32, col: i32) -> f32 {
    return abs(4.0 * z_at(row, col) - z_at(row, col - 1) - z_at(row, col + 1)
        - z_at(row - 1, col) - z_at(row + 1, col));
}

@compute @workgroup_size(256)
fn mrf(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let i = flat_group(wid, nwg) * 256u + lid;
    if (i >= p.h * p.w) {
        return;
    }
    let row = i32(i / p.w);
    let col = i32(i % p.w);
    // Candidates in the reference's order, the first minimum winning: left, right, up,
    // down (none beyond the map, none with missing depth), self.
    let cands = array<vec3<i32>, 5>(
        vec3<i32>(0, -1, select(0, 1, col > 0)),
        vec3<i32>(0, 1, select(0, 1, col < i32(p.w) - 1)),
        vec3<i32>(-1, 0, select(0, 1, row > 0)),
        vec3<i32>(1, 0, select(0, 1, row < i32(p.h) - 1)),
        vec3<i32>(0, 0, 1),
    );
    var best = 3.4e38;
    var pick = i;
    for (var k = 0u; k < 5u; k++) {
        let c = cands[k];
        if (c.z == 0) {
            continue;
        }
        let j = u32((row + c.x) * i32(p.w) + col + c.y);
        if (k < 4u && !valid(depth[j])) {
            continue;
        }
        let l = lap4(row + c.x, col + c.y);
        if (l < best) {
            best = l;
            pick = j;
        }
    }
    let hw = p.h * p.w;
    let n = vec3<f32>(raw[pick], raw[hw + pick], raw[2u * hw + pick]);
    store(i, n, !valid(depth[i]));
}
