// rasterize: one workgroup per 16x16 tile, one thread per pixel (gsplat's
// rasterize_to_pixels_fwd_kernel). The tile's Gaussians, in depth order, are loaded into
// workgroup memory in batches of 256; every pixel composites them front to back with
// the CPU renderer's constants and stops before the Gaussian that would bring its
// transmittance to 1e-4 or below; the tile stops when all its pixels have.
//
// The driver sets CHANNELS (and ACCUMULATE_PRIVATE) when it builds the pipeline: up to
// 64 channels accumulate in registers, more accumulate in the output buffer itself
// (each pixel owns its slice). Either way a pixel's weight is computed once per Gaussian
// and reused for every channel.

const CHANNELS: u32 = __CHANNELS__u;
const ACCUMULATE_PRIVATE: bool = __ACCUMULATE_PRIVATE__;
const PRIVATE_CHANNELS: u32 = __PRIVATE_CHANNELS__u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> views: array<View>;
@group(0) @binding(2) var<storage, read> projected: array<Projected>;
@group(0) @binding(3) var<storage, read> features: array<f32>;
@group(0) @binding(4) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(5) var<storage, read> ranges: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read> background: array<f32>;
@group(0) @binding(7) var<storage, read_write> colour: array<f32>;
@group(0) @binding(8) var<storage, read_write> alpha_out: array<f32>;
@group(0) @binding(9) var<storage, read_write> depth_out: array<f32>;

var<workgroup> batch_p0: array<vec4<f32>, 256>;
var<workgroup> batch_conic: array<vec4<f32>, 256>;
var<workgroup> batch_slot: array<u32, 256>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> done_total: u32;

// The view of a sub-batch tile: the last view whose first tile is <= t.
fn view_of_tile(t: u32) -> u32 {
    var lo = params.view_begin;
    var hi = params.view_end;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (views[mid].gauss.w - params.tile_base <= t) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    return lo;
}

@compute @workgroup_size(16, 16)
fn rasterize(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>,
             @builtin(local_invocation_index) li: u32) {
    let t = linear_group(wg, params);
    if (t >= params.n) {
        return;
    }
    let v = view_of_tile(t);
    let view = views[v];
    let local_tile = t - (view.gauss.w - params.tile_base);
    let tx = local_tile % view.size.z;
    let ty = local_tile / view.size.z;
    let j = tx * TILE_SIZE + lid.x;
    let i = ty * TILE_SIZE + lid.y;
    let inside = j < view.size.x && i < view.size.y;
    let px = f32(j) + 0.5;
    let py = f32(i) + 0.5;
    let pixel = view.out.x + i * view.size.x + j;
    // Slot of a projected Gaussian -> its row in the feature buffer.
    let feature_row = view.gauss.x - view.gauss.z;

    let range = ranges[t];
    var trans = 1.0;
    var done = !inside;
    var acc: array<f32, PRIVATE_CHANNELS>;
    var depth_acc = 0.0;
    let count = range.y - range.x;
    let batches = (count + WORKGROUP - 1u) / WORKGROUP;
    for (var batch = 0u; batch < batches; batch++) {
        // Stop when every pixel of the tile is done.
        if (li == 0u) {
            atomicStore(&done_count, 0u);
        }
        workgroupBarrier();
        if (done) {
            atomicAdd(&done_count, 1u);
        }
        workgroupBarrier();
        if (li == 0u) {
            done_total = atomicLoad(&done_count);
        }
        if (workgroupUniformLoad(&done_total) == WORKGROUP) {
            break;
        }
        let first = range.x + batch * WORKGROUP;
        let idx = first + li;
        if (idx < range.y) {
            let slot = sorted_slots[idx];
            batch_p0[li] = projected[slot].p0;
            batch_conic[li] = projected[slot].conic;
            batch_slot[li] = slot;
        }
        workgroupBarrier();
        let size = min(WORKGROUP, range.y - first);
        if (!done) {
            for (var k = 0u; k < size; k++) {
                let p0 = batch_p0[k];
                let c = batch_conic[k];
                let dx = p0.x - px;
                let dy = p0.y - py;
                let sigma = 0.5 * (c.x * dx * dx + c.z * dy * dy) + c.y * dx * dy;
                let a = min(params.alpha_max, p0.w * exp(-sigma));
                if (sigma < 0.0 || a < ALPHA_THRESHOLD) {
                    continue;
                }
                let next_t = trans * (1.0 - a);
                if (next_t <= TRANSMITTANCE_MIN) {
                    done = true;
                    break;
                }
                let vis = a * trans;
                let row = (batch_slot[k] + feature_row) * CHANNELS;
                if (ACCUMULATE_PRIVATE) {
                    for (var ch = 0u; ch < CHANNELS; ch++) {
                        acc[ch] += features[row + ch] * vis;
                    }
                } else {
                    for (var ch = 0u; ch < CHANNELS; ch++) {
                        colour[pixel * CHANNELS + ch] += features[row + ch] * vis;
                    }
                }
                depth_acc += p0.z * vis;
                trans = next_t;
            }
        }
        workgroupBarrier();
    }
    if (!inside) {
        return;
    }
    for (var ch = 0u; ch < CHANNELS; ch++) {
        var sum = 0.0;
        if (ACCUMULATE_PRIVATE) {
            sum = acc[ch];
        } else {
            sum = colour[pixel * CHANNELS + ch];
        }
        colour[pixel * CHANNELS + ch] = sum + trans * background[ch];
    }
    alpha_out[pixel] = 1.0 - trans;
    if (trans < 1.0) {
        depth_out[pixel] = depth_acc / (1.0 - trans);
    } else {
        depth_out[pixel] = 0.0;
    }
}
