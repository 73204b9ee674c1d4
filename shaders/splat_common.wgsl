// Shared definitions of the splatting kernels (mirrors src/render/splat/mod.rs).
// The Rust driver prepends this file to every splat shader.

const TILE_SIZE: u32 = 16u;
const ALPHA_THRESHOLD: f32 = 1.0 / 255.0;
const TRANSMITTANCE_MIN: f32 = 1e-4;
const WORKGROUP: u32 = 256u;

// One camera of a batch, with where its inputs and outputs live in the batch buffers.
struct View {
    // Rows of the world-to-camera rotation (OpenCV) with the translation in .w.
    rot0: vec4<f32>,
    rot1: vec4<f32>,
    rot2: vec4<f32>,
    // fx, fy, cx, cy.
    intr: vec4<f32>,
    // width, height, tiles_x, tiles_y.
    size: vec4<u32>,
    // First Gaussian in the Gaussian buffers, Gaussian count, first projected slot,
    // first tile (over all views of the batch).
    gauss: vec4<u32>,
    // First pixel in the output buffers.
    out: vec4<u32>,
};

// A Gaussian projected into one view (project's output).
struct Projected {
    // mean2d.x, mean2d.y, depth, opacity.
    p0: vec4<f32>,
    // conic (a, b, c) with sigma = 0.5 (a dx^2 + c dy^2) + b dx dy.
    conic: vec4<f32>,
    // Tile rectangle [x0, x1) x [y0, y1) as (x0, y0, x1, y1); empty when culled.
    rect: vec4<u32>,
};

// Per-dispatch parameters; each kernel reads the fields it needs.
struct Params {
    // Elements of the dispatch (Gaussians of the widest view, pairs, tiles...).
    n: u32,
    // Views [view_begin, view_end) of this sub-batch.
    view_begin: u32,
    view_end: u32,
    // First pair / first tile of the sub-batch in the batch-wide numbering.
    pair_base: u32,
    tile_base: u32,
    // Radix sort: bit shift of the digit, number of blocks.
    shift: u32,
    blocks: u32,
    // Rasterize: channels (the background comes in its own buffer).
    channels: u32,
    alpha_max: f32,
    eps2d: f32,
    near_plane: f32,
    far_plane: f32,
    // Number of workgroups along x of a 2D dispatch (linear index = x + y * groups_x).
    groups_x: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
};

fn linear_group(wg: vec3<u32>, p: Params) -> u32 {
    return wg.x + wg.y * p.groups_x;
}

// Workgroup memory of workgroup_exclusive_scan (only kernels that call it have it).
var<workgroup> scan_temp: array<u32, 256>;

// Exclusive scan of one value per thread over the workgroup: (prefix, total).
fn workgroup_exclusive_scan(li: u32, x: u32) -> vec2<u32> {
    scan_temp[li] = x;
    workgroupBarrier();
    for (var d = 1u; d < WORKGROUP; d = d << 1u) {
        var add = 0u;
        if (li >= d) {
            add = scan_temp[li - d];
        }
        workgroupBarrier();
        scan_temp[li] += add;
        workgroupBarrier();
    }
    let result = vec2<u32>(scan_temp[li] - x, scan_temp[WORKGROUP - 1u]);
    workgroupBarrier();
    return result;
}
