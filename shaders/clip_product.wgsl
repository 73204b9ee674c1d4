// The CLIP tower's matrix products (src/encoder/gpu_tower.rs), the GPU side of
// fused_ops::ProductPlusBias, AddProductAndBias, QuickGelu and SelfAttention's two products:
//
//   C[z] (m × n)  (+)=  alpha · A[z] (m × k) · B[z] (k × n)  [+ bias]  [then quick-GELU]
//
// over a batch z = outer · heads + inner (image, head), every operand addressed through
// strides, so attention reads q, k and v in place inside the (B·T, 3·D) q|k|v rows and
// writes each head into its columns of the (B·T, D) output, as the CPU op does. A
// workgroup computes a 64 × 64 tile of C from 16-deep slices of A and B staged in
// workgroup memory; each of its 16 × 16 threads owns 4 × 4 outputs strided by 16, so the
// writes of neighbouring threads are neighbours.

struct ProductParams {
    m: u32, n: u32, k: u32, heads: u32,
    a_off: u32, a_rs: u32, a_cs: u32, a_outer: u32,
    a_inner: u32, b_off: u32, b_rs: u32, b_cs: u32,
    b_outer: u32, b_inner: u32, c_off: u32, c_rs: u32,
    c_outer: u32, c_inner: u32, alpha: f32, flags: u32,
}

// flags
const BIAS: u32 = 1u;        // add bias[j]
const ACCUMULATE: u32 = 2u;  // C += the product (the residual stream), else C =
const QUICK_GELU: u32 = 4u;  // x · sigmoid(1.702 x) after the bias

const TILE: u32 = 64u;
const DEPTH: u32 = 16u;

@group(0) @binding(0) var<uniform> p: ProductParams;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

// [depth][16]: lane r of entry (d, y) holds row (or column) y + 16·r of the tile, so a
// thread reads its 4 rows of A and 4 columns of B at one depth as two vec4 loads.
var<workgroup> a_tile: array<vec4<f32>, 256>;
var<workgroup> b_tile: array<vec4<f32>, 256>;

@compute @workgroup_size(16, 16, 1)
fn product_plus_bias(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let outer = wg.z / p.heads;
    let inner = wg.z % p.heads;
    let a_base = p.a_off + outer * p.a_outer + inner * p.a_inner;
    let b_base = p.b_off + outer * p.b_outer + inner * p.b_inner;
    let c_base = p.c_off + outer * p.c_outer + inner * p.c_inner;
    let row0 = wg.y * TILE;
    let col0 = wg.x * TILE;
    let t = lid.y * 16u + lid.x;
    // Row r of the thread's 4 × 4 block in acc_r, column q in its q-th lane: no private
    // array, so nothing is indexed dynamically (software drivers spill those to memory).
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.k; k0 += DEPTH) {
        for (var s = 0u; s < 4u; s++) {
            let e = t + s * 256u;
            // A: consecutive threads take consecutive depths (A's rows are contiguous).
            let ad = e % DEPTH;
            let ar = e / DEPTH;
            var av = 0.0;
            if (row0 + ar < p.m && k0 + ad < p.k) {
                av = a[a_base + (row0 + ar) * p.a_rs + (k0 + ad) * p.a_cs];
            }
            a_tile[ad * 16u + ar % 16u][ar / 16u] = av;
            // B: consecutive threads take consecutive columns.
            let bc = e % TILE;
            let bd = e / TILE;
            var bv = 0.0;
            if (col0 + bc < p.n && k0 + bd < p.k) {
                bv = b[b_base + (k0 + bd) * p.b_rs + (col0 + bc) * p.b_cs];
            }
            b_tile[bd * 16u + bc % 16u][bc / 16u] = bv;
        }
        workgroupBarrier();
        for (var d = 0u; d < DEPTH; d++) {
            let av = a_tile[d * 16u + lid.y];
            let bv = b_tile[d * 16u + lid.x];
            acc0 = fma(vec4<f32>(av.x), bv, acc0);
            acc1 = fma(vec4<f32>(av.y), bv, acc1);
            acc2 = fma(vec4<f32>(av.z), bv, acc2);
            acc3 = fma(vec4<f32>(av.w), bv, acc3);
        }
        workgroupBarrier();
    }
    store_row(c_base, row0 + lid.y, col0 + lid.x, acc0);
    store_row(c_base, row0 + lid.y + 16u, col0 + lid.x, acc1);
    store_row(c_base, row0 + lid.y + 32u, col0 + lid.x, acc2);
    store_row(c_base, row0 + lid.y + 48u, col0 + lid.x, acc3);
}

fn store_row(c_base: u32, i: u32, j: u32, v: vec4<f32>) {
    store(c_base, i, j, v.x);
    store(c_base, i, j + 16u, v.y);
    store(c_base, i, j + 32u, v.z);
    store(c_base, i, j + 48u, v.w);
}

// The epilogue of one output: scale, bias, quick-GELU, accumulation.
fn store(c_base: u32, i: u32, j: u32, product: f32) {
    if (i >= p.m || j >= p.n) {
        return;
    }
    var v = p.alpha * product;
    if ((p.flags & BIAS) != 0u) {
        v += bias[j];
    }
    if ((p.flags & QUICK_GELU) != 0u) {
        v = v * (1.0 / (1.0 + exp(-(v * 1.702))));
    }
    let at = c_base + i * p.c_rs + j;
    if ((p.flags & ACCUMULATE) != 0u) {
        v += c[at];
    }
    c[at] = v;
}
