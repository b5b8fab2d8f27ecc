// The tiled core's A values at step kk, shared through an 8-wide subgroup: the eight
// invocations of a row ly need the same eight values, rows 8 ly .. 8 ly + 7 of tile_a's
// column kk. Invocation lx reads row 8 ly + lx once and subgroupBroadcast hands it to
// the others. lavapipe loads workgroup memory one invocation at a time even where every
// invocation reads the same address (Mesa 22.3), so this is 8 loads a step where the
// tile reads are 64. Needs SUBGROUP.

// Whether this invocation's subgroup is exactly row ly's eight invocations, lane i at
// lx = i (the broadcasts below assume it). Subgroup-uniform; false keeps the tile reads.
fn a_can_share(lid: vec3<u32>) -> bool {
    var ok = true;
    for (var i = 0u; i < 8u; i++) {
        ok = ok && subgroupShuffle(lid.x, i) == i && subgroupShuffle(lid.y, i) == lid.y;
    }
    return subgroupAll(ok);
}

fn a_column(kk: u32, lid: vec3<u32>, share: bool) -> array<vec4<f32>, 2> {
    if (!share) {
        return array<vec4<f32>, 2>(tile_a[kk * 16u + 2u * lid.y],
                                   tile_a[kk * 16u + 2u * lid.y + 1u]);
    }
    let mine = tile_a[kk * 16u + 2u * lid.y + lid.x / 4u][lid.x % 4u];
    return array<vec4<f32>, 2>(
        vec4<f32>(subgroupBroadcast(mine, 0u), subgroupBroadcast(mine, 1u),
                  subgroupBroadcast(mine, 2u), subgroupBroadcast(mine, 3u)),
        vec4<f32>(subgroupBroadcast(mine, 4u), subgroupBroadcast(mine, 5u),
                  subgroupBroadcast(mine, 6u), subgroupBroadcast(mine, 7u)));
}
