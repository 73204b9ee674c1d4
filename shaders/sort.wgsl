// Stable least-significant-digit radix sort of (key, value) u32 pairs, 8 bits per pass,
// with no subgroup operations (lavapipe reports subgroups of 8, NVIDIA 32; neither is
// assumed). Per pass: sort_histogram counts the digits of each block of SORT_BLOCK keys
// (digit-major table), the driver's exclusive scan turns the table into each block's
// first output position per digit, and sort_scatter moves each block's keys there in
// rounds of 256, ranking them stably by a local split sort (2 bits per step) in
// workgroup memory.

const SORT_ROUNDS: u32 = 8u;
const SORT_BLOCK: u32 = 2048u; // WORKGROUP * SORT_ROUNDS
const RADIX: u32 = 256u;
// Flag on the digit of a key past the end of the input: never written out.
const INVALID_DIGIT: u32 = 256u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> keys_in: array<u32>;
@group(0) @binding(2) var<storage, read> values_in: array<u32>;
@group(0) @binding(3) var<storage, read_write> block_table: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;

var<workgroup> histogram: array<atomic<u32>, 256>;
var<workgroup> local_keys: array<u32, 256>;
var<workgroup> local_values: array<u32, 256>;
var<workgroup> local_digits: array<u32, 256>;
var<workgroup> digit_start: array<u32, 256>;
var<workgroup> running: array<u32, 256>;

fn digit_of(key: u32) -> u32 {
    return (key >> params.shift) & (RADIX - 1u);
}

@compute @workgroup_size(256)
fn sort_histogram(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = linear_group(wg, params);
    if (b >= params.blocks) {
        return;
    }
    atomicStore(&histogram[li], 0u);
    workgroupBarrier();
    for (var r = 0u; r < SORT_ROUNDS; r++) {
        let i = b * SORT_BLOCK + r * WORKGROUP + li;
        if (i < params.n) {
            atomicAdd(&histogram[digit_of(keys_in[i])], 1u);
        }
    }
    workgroupBarrier();
    block_table[li * params.blocks + b] = atomicLoad(&histogram[li]);
}

@compute @workgroup_size(256)
fn sort_scatter(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let b = linear_group(wg, params);
    if (b >= params.blocks) {
        return;
    }
    // block_table holds the scanned table: this block's first output position per digit.
    running[li] = block_table[li * params.blocks + b];
    workgroupBarrier();
    for (var r = 0u; r < SORT_ROUNDS; r++) {
        let first = b * SORT_BLOCK + r * WORKGROUP;
        if (first >= params.n) {
            break;
        }
        let i = first + li;
        var key = 0u;
        var value = 0u;
        // Past the end: digit 255 plus the INVALID_DIGIT flag. Such keys sit at the end of
        // the round already, so a stable sort on the low 8 bits keeps them last.
        var digit = INVALID_DIGIT | (RADIX - 1u);
        if (i < params.n) {
            key = keys_in[i];
            value = values_in[i];
            digit = digit_of(key);
        }
        // Stable split sort of the round, two bits at a time: one workgroup scan of packed
        // counters (10 bits each for values 0, 1, 2; value 3's count is what is left) ranks
        // every key among the keys before it with the same two bits.
        for (var part = 0u; part < 4u; part++) {
            let two = (digit >> (2u * part)) & 3u;
            var packed = 0u;
            if (two < 3u) {
                packed = 1u << (10u * two);
            }
            let scan = workgroup_exclusive_scan(li, packed);
            let p0 = scan.x & 1023u;
            let p1 = (scan.x >> 10u) & 1023u;
            let p2 = (scan.x >> 20u) & 1023u;
            let t0 = scan.y & 1023u;
            let t1 = (scan.y >> 10u) & 1023u;
            let t2 = (scan.y >> 20u) & 1023u;
            var pos = t0 + t1 + t2 + (li - p0 - p1 - p2);
            if (two == 0u) {
                pos = p0;
            } else if (two == 1u) {
                pos = t0 + p1;
            } else if (two == 2u) {
                pos = t0 + t1 + p2;
            }
            local_keys[pos] = key;
            local_values[pos] = value;
            local_digits[pos] = digit;
            workgroupBarrier();
            key = local_keys[li];
            value = local_values[li];
            digit = local_digits[li];
            workgroupBarrier();
        }
        // Thread li now holds the round's li-th element in digit order.
        let run_start = li == 0u || local_digits[li - 1u] != digit;
        if (digit < RADIX && run_start) {
            digit_start[digit] = li;
        }
        workgroupBarrier();
        if (digit < RADIX) {
            let dest = running[digit] + (li - digit_start[digit]);
            keys_out[dest] = key;
            values_out[dest] = value;
        }
        workgroupBarrier();
        let run_end = li + 1u == WORKGROUP || local_digits[li + 1u] != digit;
        if (digit < RADIX && run_end) {
            running[digit] += li + 1u - digit_start[digit];
        }
        workgroupBarrier();
    }
}

// After sorting by depth: each pair's tile key and slot, in depth order, for the
// second (stable) sort by tile.
@group(0) @binding(6) var<storage, read> gather_keys: array<u32>;
@group(0) @binding(7) var<storage, read> gather_values: array<u32>;

@compute @workgroup_size(256)
fn sort_gather(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let j = linear_group(wg, params) * WORKGROUP + li;
    if (j >= params.n) {
        return;
    }
    let k = values_in[j];
    keys_out[j] = gather_keys[k];
    values_out[j] = gather_values[k];
}
