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

// Tiled: a 64x64 block of C per workgroup of 16x16 invocations. Invocation (lx, ly) holds
// the 4x4 register block at rows 4 ly + i, columns 4 lx + j, as four vec4 rows; K advances
// 16 at a time through workgroup memory, where both tiles are stored k-major as vec4 so
// each k step is two vec4 loads and four vec4 FMAs. Grid: (ceil(N/64), ceil(M/64), batch).
const TILE_M: u32 = 64u;
const TILE_N: u32 = 64u;
const TILE_K: u32 = 16u;

var<workgroup> tile_a: array<vec4<f32>, 256>; // [TILE_K][TILE_M / 4]
var<workgroup> tile_b: array<vec4<f32>, 256>; // [TILE_K][TILE_N / 4]

@compute @workgroup_size(16, 16)
fn gemm_tiled(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let d = dims();
    let batch = wid.z;
    let m0 = wid.y * TILE_M;
    let n0 = wid.x * TILE_N;
    let t = lid.y * 16u + lid.x;
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < d.z; k0 += TILE_K) {
        // Each invocation fills one vec4 of each tile: 4 consecutive m (or n) at one k.
        // A rows are contiguous along k, so neighbouring invocations take neighbouring k.
        let ak = t % TILE_K;
        let am = (t / TILE_K) * 4u;
        var va = vec4<f32>();
        for (var i = 0u; i < 4u; i++) {
            if (m0 + am + i < d.x && k0 + ak < d.z) {
                va[i] = load_a(batch, m0 + am + i, k0 + ak);
            }
        }
        tile_a[ak * 16u + am / 4u] = va;
        var bk = t / 16u;
        var bn = (t % 16u) * 4u;
        if (B_ALONG_K) {
            bk = t % TILE_K;
            bn = (t / TILE_K) * 4u;
        }
        var vb = vec4<f32>();
        for (var j = 0u; j < 4u; j++) {
            if (k0 + bk < d.z && n0 + bn + j < d.y) {
                vb[j] = load_b(batch, k0 + bk, n0 + bn + j);
            }
        }
        tile_b[bk * 16u + bn / 4u] = vb;
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk++) {
            let a4 = tile_a[kk * 16u + lid.y];
            let b4 = tile_b[kk * 16u + lid.x];
            acc[0] = fma(vec4<f32>(a4.x), b4, acc[0]);
            acc[1] = fma(vec4<f32>(a4.y), b4, acc[1]);
            acc[2] = fma(vec4<f32>(a4.z), b4, acc[2]);
            acc[3] = fma(vec4<f32>(a4.w), b4, acc[3]);
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + 4u * lid.y + i;
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + 4u * lid.x + j;
            if (m < d.x && n < d.y) {
                store_c(batch, m, n, acc[i][j]);
            }
        }
    }
}
