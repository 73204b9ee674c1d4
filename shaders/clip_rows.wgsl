// Row-wise work of the CLIP tower (src/encoder/gpu_tower.rs), one workgroup per row:
// layer_norm_rows mirrors fused_ops::LayerNormRows (mean, then the variance from a second
// pass over the row, as PyTorch), softmax_rows the softmax inside
// fused_ops::SelfAttention. Rows are addressed by an offset and a row stride, so the
// post-layernorm reads the class tokens in place.

struct RowParams {
    rows: u32, width: u32, in_off: u32, in_rs: u32,
    out_off: u32, out_rs: u32, groups_x: u32, eps: f32,
}

const THREADS: u32 = 128u;

@group(0) @binding(0) var<uniform> p: RowParams;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta: array<f32>;
@group(0) @binding(4) var<storage, read_write> dst: array<f32>;

var<workgroup> partial: array<f32, THREADS>;

// The sum of every thread's `v` over the workgroup (a fixed tree: the same bits each run).
fn workgroup_sum(t: u32, v: f32) -> f32 {
    partial[t] = v;
    workgroupBarrier();
    for (var s = THREADS / 2u; s > 0u; s /= 2u) {
        if (t < s) {
            partial[t] += partial[t + s];
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

fn workgroup_max(t: u32, v: f32) -> f32 {
    partial[t] = v;
    workgroupBarrier();
    for (var s = THREADS / 2u; s > 0u; s /= 2u) {
        if (t < s) {
            partial[t] = max(partial[t], partial[t + s]);
        }
        workgroupBarrier();
    }
    let total = partial[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(128, 1, 1)
fn layer_norm_rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.y * p.groups_x + wg.x;
    // The whole workgroup leaves together, so the barriers stay uniform.
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let s = p.in_off + row * p.in_rs;
    let o = p.out_off + row * p.out_rs;
    var sum = 0.0;
    for (var j = t; j < p.width; j += THREADS) {
        sum += src[s + j];
    }
    let mean = workgroup_sum(t, sum) / f32(p.width);
    var sq = 0.0;
    for (var j = t; j < p.width; j += THREADS) {
        let d = src[s + j] - mean;
        sq += d * d;
    }
    let inv = 1.0 / sqrt(workgroup_sum(t, sq) / f32(p.width) + p.eps);
    for (var j = t; j < p.width; j += THREADS) {
        dst[o + j] = (src[s + j] - mean) * inv * gamma[j] + beta[j];
    }
}

@group(0) @binding(5) var<storage, read_write> scores: array<f32>;

// In place over rows of `width` scores: exp(x - max) / Σ exp(x - max).
@compute @workgroup_size(128, 1, 1)
fn softmax_rows(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.y * p.groups_x + wg.x;
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let s = p.in_off + row * p.in_rs;
    var m = -3.402823e38;
    for (var j = t; j < p.width; j += THREADS) {
        m = max(m, scores[s + j]);
    }
    let top = workgroup_max(t, m);
    var sum = 0.0;
    for (var j = t; j < p.width; j += THREADS) {
        let e = exp(scores[s + j] - top);
        scores[s + j] = e;
        sum += e;
    }
    let inv = 1.0 / workgroup_sum(t, sum);
    for (var j = t; j < p.width; j += THREADS) {
        scores[s + j] *= inv;
    }
}

// The token rows of each image: the class embedding, then the patch embeddings, each plus
// its position embedding. One thread per value; `rows` is the number of images · tokens,
// `width` D, `in_rs` the patch count per image.
@group(0) @binding(6) var<storage, read> class_embedding: array<f32>;
@group(0) @binding(7) var<storage, read> position_embedding: array<f32>;

@compute @workgroup_size(128, 1, 1)
fn embed_tokens(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let e = (wg.y * p.groups_x + wg.x) * THREADS + lid.x;
    if (e >= p.rows * p.width) {
        return;
    }
    let d = p.width;
    let tokens = p.in_rs + 1u;
    let row = e / d;
    let j = e % d;
    let image = row / tokens;
    let token = row % tokens;
    var v = class_embedding[j];
    if (token > 0u) {
        v = src[(image * p.in_rs + token - 1u) * d + j];
    }
    dst[e] = v + position_embedding[token * d + j];
}
