// The tiled core's A values at step kk: rows 8 ly .. 8 ly + 7 of tile_a's column kk, as
// two vec4, each invocation reading them from the tile.

fn a_can_share(lid: vec3<u32>) -> bool {
    return false;
}

fn a_column(kk: u32, lid: vec3<u32>, share: bool) -> array<vec4<f32>, 2> {
    return array<vec4<f32>, 2>(tile_a[kk * 16u + 2u * lid.y], tile_a[kk * 16u + 2u * lid.y + 1u]);
}
