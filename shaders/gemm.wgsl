// GEMM core shared by matmul, conv2d and conv_transpose: C[batch] = A[batch] @ B[batch].
// The including kernel defines how operands are addressed:
//   fn dims() -> vec3<u32>                       // (M, N, K)
//   fn load_a(batch: u32, m: u32, k: u32) -> f32 // called only in range
//   fn load_b(batch: u32, k: u32, n: u32) -> f32 // called only in range
//   fn store_c(batch: u32, m: u32, n: u32, acc: f32) // epilogue, called only in range
//   const B_ALONG_K: bool                        // B is contiguous along k (else along n)
// The batch is workgroup_id.z. Accumulation is f32.

// Plain: one invocation per output element. Grid: (ceil(N/16), ceil(M/16), batch).
@compute @workgroup_size(16, 16)
fn gemm_plain(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = dims();
    let n = gid.x;
    let m = gid.y;
    if (m >= d.x || n >= d.y) {
        return;
    }
    var acc = 0.0;
    for (var k = 0u; k < d.z; k++) {
        acc += load_a(gid.z, m, k) * load_b(gid.z, k, n);
    }
    store_c(gid.z, m, n, acc);
}

// Tiled: a 64x64 block of C per workgroup of 16x16 invocations, each holding a 4x4
// register block (rows ly + 16i, columns lx + 16j); K advances 16 at a time through
// workgroup memory. Grid: (ceil(N/64), ceil(M/64), batch).
const TILE_M: u32 = 64u;
const TILE_N: u32 = 64u;
const TILE_K: u32 = 16u;

var<workgroup> tile_a: array<f32, 1024>; // [TILE_K][TILE_M]
var<workgroup> tile_b: array<f32, 1024>; // [TILE_K][TILE_N]

@compute @workgroup_size(16, 16)
fn gemm_tiled(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let d = dims();
    let batch = wid.z;
    let m0 = wid.y * TILE_M;
    let n0 = wid.x * TILE_N;
    let t = lid.y * 16u + lid.x;
    var acc: array<f32, 16>;
    for (var k0 = 0u; k0 < d.z; k0 += TILE_K) {
        for (var i = 0u; i < 4u; i++) {
            let e = t + i * 256u;
            // A rows are contiguous along k: neighbouring invocations read neighbouring k.
            let am = e / TILE_K;
            let ak = e % TILE_K;
            var va = 0.0;
            if (m0 + am < d.x && k0 + ak < d.z) {
                va = load_a(batch, m0 + am, k0 + ak);
            }
            tile_a[ak * TILE_M + am] = va;
            var bk = e / TILE_N;
            var bn = e % TILE_N;
            if (B_ALONG_K) {
                bn = e / TILE_K;
                bk = e % TILE_K;
            }
            var vb = 0.0;
            if (k0 + bk < d.z && n0 + bn < d.y) {
                vb = load_b(batch, k0 + bk, n0 + bn);
            }
            tile_b[bk * TILE_N + bn] = vb;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk++) {
            var ra: array<f32, 4>;
            var rb: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                ra[i] = tile_a[kk * TILE_M + lid.y + 16u * i];
                rb[i] = tile_b[kk * TILE_N + lid.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i * 4u + j] = fma(ra[i], rb[j], acc[i * 4u + j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + lid.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + lid.x + 16u * j;
            if (m < d.x && n < d.y) {
                store_c(batch, m, n, acc[i * 4u + j]);
            }
        }
    }
}
