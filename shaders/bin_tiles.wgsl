// bin_tiles: after the exclusive prefix sum of project's tile counts, every visible
// Gaussian writes its (tile, depth, slot) pairs into its own range, tiles in row order
// (as bin_tiles on the CPU). Dispatch as project.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> views: array<View>;
@group(0) @binding(2) var<storage, read> projected: array<Projected>;
@group(0) @binding(3) var<storage, read> pair_offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> depth_keys: array<u32>;
@group(0) @binding(5) var<storage, read_write> pair_index: array<u32>;
@group(0) @binding(6) var<storage, read_write> tile_keys: array<u32>;
@group(0) @binding(7) var<storage, read_write> pair_slots: array<u32>;

@compute @workgroup_size(256)
fn bin_tiles(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let v = params.view_begin + wg.y;
    let i = wg.x * WORKGROUP + li;
    if (v >= params.view_end) {
        return;
    }
    let view = views[v];
    if (i >= view.gauss.y) {
        return;
    }
    let slot = view.gauss.z + i;
    let rect = projected[slot].rect;
    if (rect.z <= rect.x || rect.w <= rect.y) {
        return;
    }
    // Positive floats order like their bit patterns.
    let depth = bitcast<u32>(projected[slot].p0.z);
    let tile0 = view.gauss.w - params.tile_base;
    var k = pair_offsets[slot] - params.pair_base;
    for (var ty = rect.y; ty < rect.w; ty++) {
        for (var tx = rect.x; tx < rect.z; tx++) {
            depth_keys[k] = depth;
            pair_index[k] = k;
            tile_keys[k] = tile0 + ty * view.size.z + tx;
            pair_slots[k] = slot;
            k++;
        }
    }
}
