// tile_ranges: the [start, end) range of every tile in the sorted pairs (the range
// buffer is cleared to zeros first, so tiles without pairs stay empty).

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> sorted_tiles: array<u32>;
@group(0) @binding(2) var<storage, read_write> ranges: array<vec2<u32>>;

@compute @workgroup_size(256)
fn tile_ranges(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let i = linear_group(wg, params) * WORKGROUP + li;
    if (i >= params.n) {
        return;
    }
    let t = sorted_tiles[i];
    if (i == 0u || sorted_tiles[i - 1u] != t) {
        ranges[t].x = i;
    }
    if (i + 1u == params.n || sorted_tiles[i + 1u] != t) {
        ranges[t].y = i + 1u;
    }
}
