// Sharing a row's values through an 8-wide subgroup, for kernels on 8x8 invocations
// whose eight invocations of a row ly all read the same eight values (rows 8 ly ..
// 8 ly + 7 of a column of a workgroup tile): the GEMM's tiled core (A) and the tiled
// attention (Q, then P). Invocation lx reads row 8 ly + lx alone and rows8_broadcast
// hands the eight to every invocation. lavapipe loads workgroup memory one invocation at
// a time even where every invocation reads the same address (Mesa 22.3), so this is 8
// loads where the shared reads were 64. Needs SUBGROUP. rows8_none.wgsl is the other
// form of this part.

// Whether this invocation's subgroup is exactly row ly's eight invocations, lane i at
// lx = i, as rows8_broadcast assumes. Subgroup-uniform; where false, kernels keep their
// shared reads.
fn rows8_can_share(lid: vec3<u32>) -> bool {
    var ok = true;
    for (var i = 0u; i < 8u; i++) {
        ok = ok && subgroupShuffle(lid.x, i) == i && subgroupShuffle(lid.y, i) == lid.y;
    }
    return subgroupAll(ok);
}

// Lanes 0..7's `mine`, as rows 8 ly + 0..3 and 8 ly + 4..7. Only where rows8_can_share.
fn rows8_broadcast(mine: f32) -> array<vec4<f32>, 2> {
    return array<vec4<f32>, 2>(
        vec4<f32>(subgroupBroadcast(mine, 0u), subgroupBroadcast(mine, 1u),
                  subgroupBroadcast(mine, 2u), subgroupBroadcast(mine, 3u)),
        vec4<f32>(subgroupBroadcast(mine, 4u), subgroupBroadcast(mine, 5u),
                  subgroupBroadcast(mine, 6u), subgroupBroadcast(mine, 7u)));
}

// The maximum of `v` over the row's eight lanes, per component. Only where
// rows8_can_share.
fn rows8_max(v: vec4<f32>) -> vec4<f32> {
    return subgroupMax(v);
}
