// Exclusive prefix sum of u32 over any length: scan_blocks scans blocks of 256 and writes
// each block's total; the driver scans the totals the same way (recursively) and
// scan_add adds each block's offset. No subgroup operations: one element per thread,
// Hillis-Steele steps in workgroup memory (workgroup_exclusive_scan in
// splat_common.wgsl), so any subgroup size gives the same result.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;

@compute @workgroup_size(256)
fn scan_blocks(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = linear_group(wg, params);
    let i = b * WORKGROUP + li;
    var x = 0u;
    if (i < params.n) {
        x = data[i];
    }
    let scan = workgroup_exclusive_scan(li, x);
    if (i < params.n) {
        data[i] = scan.x;
    }
    // A 2D-folded dispatch may have groups past the last block: they write nothing.
    if (li == 0u && b < (params.n + WORKGROUP - 1u) / WORKGROUP) {
        block_sums[b] = scan.y;
    }
}

@compute @workgroup_size(256)
fn scan_add(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = linear_group(wg, params);
    let i = b * WORKGROUP + li;
    if (i < params.n) {
        data[i] += block_sums[b];
    }
}
