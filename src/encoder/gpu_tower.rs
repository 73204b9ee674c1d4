//! CLIP's vision tower on wgpu compute kernels (`shaders/clip_product.wgsl`,
//! `shaders/clip_rows.wgsl`), op for op the fused CPU forward of [`super::vision_tower`]
//! and over the same arrays (transposed weights, q|k|v side by side):
//!
//! - the patch embedding is a matrix product of the image's patches (unfolded on the host,
//!   channel-major as the convolution's weight) with the weight, then `embed_tokens` adds
//!   the class token and the position embeddings;
//! - `layer_norm_rows` mirrors [`super::fused_ops::LayerNormRows`] (two-pass variance);
//! - `product_plus_bias` is [`super::fused_ops::ProductPlusBias`], with quick-GELU fused for
//!   fc1 and accumulation onto the residual stream for out_proj and fc2
//!   ([`super::fused_ops::AddProductAndBias`]);
//! - attention ([`super::fused_ops::SelfAttention`]) is two strided batched products over
//!   (image, head) reading q, k and v in place, with `softmax_rows` between them.
//!
//! A batch runs in chunks of images whose every buffer fits one storage binding; each chunk
//! is one submission, and its tokens and pooled class rows come back in one readback. The
//! visual projection and the patch grid's post-layernorm stay on the host (one small product
//! per image), shared with the CPU forwards. Every output is computed by one thread in a
//! fixed order, so a given adapter gives the same bits on every run; across adapters (and
//! against the CPU) the rounding differs, within the tolerance `tests/gpu_clip.rs` checks.

use anyhow::{bail, Result};
use bytemuck::{Pod, Zeroable};
use candle_core::{Device, Tensor};
use wgpu::util::DeviceExt;

use super::clip::ClipConfig;
use super::vision_tower::{Norm, VisionTower};
use crate::gpu::{AdapterDescription, OpenedDevice};

const PRODUCT: &str = include_str!("../../shaders/clip_product.wgsl");
const ROWS: &str = include_str!("../../shaders/clip_rows.wgsl");

/// clip_product.wgsl's flags.
const BIAS: u32 = 1;
const ACCUMULATE: u32 = 2;
const QUICK_GELU: u32 = 4;
/// clip_product.wgsl's output tile and clip_rows.wgsl's workgroup.
const TILE: u32 = 64;
const ROW_THREADS: u32 = 128;

/// Images per submission at most: more would only grow the buffers (at 64 the largest
/// kernels already fill any GPU the pipeline targets).
const MAX_CHUNK: usize = 64;
/// GPU memory of one chunk's activations, all buffers together.
const CHUNK_BUDGET: u64 = 2 << 30;

#[derive(Copy, Clone, Pod, Zeroable, Default)]
#[repr(C)]
struct ProductParams {
    m: u32,
    n: u32,
    k: u32,
    heads: u32,
    a_off: u32,
    a_rs: u32,
    a_cs: u32,
    a_outer: u32,
    a_inner: u32,
    b_off: u32,
    b_rs: u32,
    b_cs: u32,
    b_outer: u32,
    b_inner: u32,
    c_off: u32,
    c_rs: u32,
    c_outer: u32,
    c_inner: u32,
    alpha: f32,
    flags: u32,
}

#[derive(Copy, Clone, Pod, Zeroable, Default)]
#[repr(C)]
struct RowParams {
    rows: u32,
    width: u32,
    in_off: u32,
    in_rs: u32,
    out_off: u32,
    out_rs: u32,
    groups_x: u32,
    eps: f32,
}

/// A matrix operand of a product: element (i, j) of batch entry (outer, inner) is
/// `buf[off + outer·outer_stride + inner·inner_stride + i·rs + j·cs]`.
#[derive(Clone, Copy)]
struct Operand<'a> {
    buf: &'a wgpu::Buffer,
    off: u32,
    rs: u32,
    cs: u32,
    outer: u32,
    inner: u32,
}

impl<'a> Operand<'a> {
    /// A plain row-major matrix with `rs` values per row.
    fn rows(buf: &'a wgpu::Buffer, rs: usize) -> Operand<'a> {
        Operand { buf, off: 0, rs: rs as u32, cs: 1, outer: 0, inner: 0 }
    }
}

/// The shape of one product dispatch: (m × k) · (k × n) over `outer` · `heads` entries.
struct Product {
    m: usize,
    n: usize,
    k: usize,
    outer: usize,
    heads: usize,
    alpha: f32,
    flags: u32,
}

struct LayerBuffers {
    ln1: (wgpu::Buffer, wgpu::Buffer),
    qkv_w: wgpu::Buffer,
    qkv_b: wgpu::Buffer,
    out_w: wgpu::Buffer,
    out_b: wgpu::Buffer,
    ln2: (wgpu::Buffer, wgpu::Buffer),
    fc1_w: wgpu::Buffer,
    fc1_b: wgpu::Buffer,
    fc2_w: wgpu::Buffer,
    fc2_b: wgpu::Buffer,
}

struct Kernels {
    product: wgpu::ComputePipeline,
    layer_norm: wgpu::ComputePipeline,
    softmax: wgpu::ComputePipeline,
    embed: wgpu::ComputePipeline,
}

/// The vision tower's weights on a wgpu device, with its kernels built.
pub struct GpuTower {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: AdapterDescription,
    max_binding: u64,
    max_groups: u32,
    kernels: Kernels,
    config: ClipConfig,
    /// Images per submission at most ([`MAX_CHUNK`] unless a test asks for fewer).
    chunk_limit: usize,
    /// (3·p², D): the convolution's weight as a matrix, rows channel-major like the patches.
    patch_weight: wgpu::Buffer,
    class_embedding: wgpu::Buffer,
    position_embedding: wgpu::Buffer,
    pre_layrnorm: (wgpu::Buffer, wgpu::Buffer),
    layers: Vec<LayerBuffers>,
    post_layernorm_gpu: (wgpu::Buffer, wgpu::Buffer),
    /// The same post-layernorm on the host, for the projected patch grid.
    post_layernorm: Norm,
    /// Bound where a product has no bias (never read).
    no_bias: wgpu::Buffer,
}

impl GpuTower {
    /// Uploads the fused CPU tower's arrays to an opened device and builds the kernels.
    pub fn new(tower: VisionTower, config: &ClipConfig, opened: OpenedDevice) -> Result<GpuTower> {
        let OpenedDevice { device, queue, adapter, limits } = opened;
        let max_binding = limits.max_storage_buffer_binding_size.min(limits.max_buffer_size);
        let upload = |name: &str, values: &[f32]| -> Result<wgpu::Buffer> {
            let bytes = std::mem::size_of_val(values) as u64;
            if bytes > max_binding {
                bail!(
                    "GPU CLIP: the {name} weights ({bytes} bytes) exceed adapter {}'s storage binding limit of {max_binding} bytes",
                    adapter.name
                );
            }
            Ok(device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(name),
                contents: bytemuck::cast_slice(values),
                usage: wgpu::BufferUsages::STORAGE,
            }))
        };
        let tensor =
            |name: &str, t: &Tensor| -> Result<wgpu::Buffer> { upload(name, &t.flatten_all()?.to_vec1::<f32>()?) };
        let norm = |name: &str, n: &Norm| -> Result<(wgpu::Buffer, wgpu::Buffer)> {
            Ok((upload(name, &n.gamma)?, upload(name, &n.beta)?))
        };
        let d = config.hidden;
        let p = config.patch;
        // (D, 3, p, p) → (D, 3·p²) → (3·p², D).
        let patch_weight = tower.patch_embedding.weight().reshape((d, 3 * p * p))?.t()?.contiguous()?;
        let mut layers = Vec::with_capacity(tower.layers.len());
        for (l, layer) in tower.layers.iter().enumerate() {
            let at = |what: &str| format!("layer {l} {what}");
            layers.push(LayerBuffers {
                ln1: norm(&at("layer_norm1"), &layer.layer_norm1)?,
                qkv_w: tensor(&at("q|k|v"), &layer.qkv_weight)?,
                qkv_b: upload(&at("q|k|v bias"), &layer.qkv_bias)?,
                out_w: tensor(&at("out_proj"), &layer.out_weight)?,
                out_b: upload(&at("out_proj bias"), &layer.out_bias)?,
                ln2: norm(&at("layer_norm2"), &layer.layer_norm2)?,
                fc1_w: tensor(&at("fc1"), &layer.fc1_weight)?,
                fc1_b: upload(&at("fc1 bias"), &layer.fc1_bias)?,
                fc2_w: tensor(&at("fc2"), &layer.fc2_weight)?,
                fc2_b: upload(&at("fc2 bias"), &layer.fc2_bias)?,
            });
        }
        let kernels = Kernels {
            product: crate::gpu::build_kernel(&device, PRODUCT, "product_plus_bias")?,
            layer_norm: crate::gpu::build_kernel(&device, ROWS, "layer_norm_rows")?,
            softmax: crate::gpu::build_kernel(&device, ROWS, "softmax_rows")?,
            embed: crate::gpu::build_kernel(&device, ROWS, "embed_tokens")?,
        };
        Ok(GpuTower {
            patch_weight: tensor("patch_embedding", &patch_weight)?,
            class_embedding: tensor("class_embedding", &tower.class_embedding)?,
            position_embedding: tensor("position_embedding", &tower.position_embedding)?,
            pre_layrnorm: norm("pre_layrnorm", &tower.pre_layrnorm)?,
            post_layernorm_gpu: norm("post_layernorm", &tower.post_layernorm)?,
            no_bias: upload("no bias", &[0.0; 4])?,
            layers,
            post_layernorm: tower.post_layernorm,
            max_groups: limits.max_compute_workgroups_per_dimension,
            device,
            queue,
            adapter,
            max_binding,
            kernels,
            config: config.clone(),
            chunk_limit: MAX_CHUNK,
        })
    }

    /// At most `images` images per submission (at least 1).
    pub fn limit_chunk(&mut self, images: usize) {
        self.chunk_limit = images.clamp(1, MAX_CHUNK);
    }

    pub fn adapter(&self) -> &AdapterDescription {
        &self.adapter
    }

    /// The post-layernorm over the last dimension of any (…, D) tensor (on the host).
    pub fn post_layernorm(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.post_layernorm.forward(&x.contiguous()?)
    }

    /// Bytes of each activation buffer per image: patches in, patch embeddings, x, h,
    /// q|k|v, attention output, scores, MLP hidden, pooled.
    fn image_bytes(&self) -> [u64; 9] {
        let c = &self.config;
        let (d, f, h) = (c.hidden as u64, c.intermediate as u64, c.heads as u64);
        let g2 = (c.grid() * c.grid()) as u64;
        let t = g2 + 1;
        let pp = (3 * c.patch * c.patch) as u64;
        [g2 * pp, g2 * d, t * d, t * d, t * 3 * d, t * d, h * t * t, t * f, d].map(|v| v * 4)
    }

    /// Images per submission: every buffer within one binding, all within the budget.
    fn chunk_images(&self) -> Result<usize> {
        let per = self.image_bytes();
        let largest = per.iter().copied().max().unwrap_or(0).max(1);
        let total: u64 = per.iter().sum();
        let n = (self.max_binding / largest).min(CHUNK_BUDGET / total.max(1)).min(self.chunk_limit as u64);
        if n == 0 {
            bail!(
                "GPU CLIP: one image needs a storage binding of {largest} bytes; adapter {} allows {}",
                self.adapter.name,
                self.max_binding
            );
        }
        Ok(n as usize)
    }

    /// (B, 3, S, S) normalised pixels → ((B, T, D) last-layer tokens, (B, D) pooled), as
    /// [`VisionTower::forward`]. wgpu errors (validation, out of memory) are returned.
    pub fn forward(&self, pixels: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = &self.config;
        let (b, ch, h, w) = pixels.dims4()?;
        if ch != 3 || h != c.image || w != c.image {
            bail!("GPU CLIP: pixels are ({b}, {ch}, {h}, {w}), the model wants (B, 3, {}, {})", c.image, c.image);
        }
        let px: Vec<f32> = pixels.flatten_all()?.to_vec1()?;
        let (t, d) = (c.grid() * c.grid() + 1, c.hidden);
        let per_image = 3 * c.image * c.image;
        let chunk = self.chunk_images()?;
        let mut last = Vec::with_capacity(b * t * d);
        let mut pooled = Vec::with_capacity(b * d);
        crate::gpu::catching_errors(&self.device, &format!("GPU CLIP on {}", self.adapter.name), || {
            for start in (0..b).step_by(chunk) {
                let n = chunk.min(b - start);
                self.forward_chunk(&px[start * per_image..(start + n) * per_image], n, (&mut last, &mut pooled))?;
            }
            Ok(())
        })?;
        Ok((Tensor::from_vec(last, (b, t, d), &Device::Cpu)?, Tensor::from_vec(pooled, (b, d), &Device::Cpu)?))
    }

    fn buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).next_multiple_of(4),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// One submission of `n` images: their tokens and pooled rows, read back and appended
    /// to `last` and `pooled`.
    fn forward_chunk(&self, px: &[f32], n: usize, (last, pooled): (&mut Vec<f32>, &mut Vec<f32>)) -> Result<()> {
        let c = &self.config;
        let (d, f, heads, p, s, g) = (c.hidden, c.intermediate, c.heads, c.patch, c.image, c.grid());
        let (g2, t, hd) = (g * g, g * g + 1, c.hidden / c.heads);
        let pp = 3 * p * p;
        // Patches unfolded as the convolution reads them: row (image, gy, gx), column
        // (channel, ky, kx).
        let mut patches = vec![0f32; n * g2 * pp];
        for (img, dst) in patches.chunks_mut(g2 * pp).enumerate() {
            let src = &px[img * 3 * s * s..(img + 1) * 3 * s * s];
            for (k, row) in dst.chunks_mut(pp).enumerate() {
                let (gy, gx) = (k / g, k % g);
                for ch in 0..3 {
                    for ky in 0..p {
                        let from = ch * s * s + (gy * p + ky) * s + gx * p;
                        row[(ch * p + ky) * p..(ch * p + ky + 1) * p].copy_from_slice(&src[from..from + p]);
                    }
                }
            }
        }
        let per = self.image_bytes().map(|v| v * n as u64);
        let patches_in = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("patches"),
            contents: bytemuck::cast_slice(&patches),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let patch_out = self.buffer("patch embeddings", per[1]);
        let x = self.buffer("residual stream", per[2]);
        let h = self.buffer("normalised", per[3]);
        let qkv = self.buffer("q|k|v", per[4]);
        let attn = self.buffer("attention", per[5]);
        let scores = self.buffer("scores", per[6]);
        let mlp = self.buffer("mlp", per[7]);
        let pooled_rows = self.buffer("pooled", per[8]);
        let mut enc = self.device.create_command_encoder(&Default::default());
        let rows = n * t;
        let plain =
            |m: usize, n_: usize, k: usize, flags: u32| Product { m, n: n_, k, outer: 1, heads: 1, alpha: 1.0, flags };

        self.product(
            &mut enc,
            &plain(n * g2, d, pp, 0),
            Operand::rows(&patches_in, pp),
            Operand::rows(&self.patch_weight, d),
            None,
            Operand::rows(&patch_out, d),
        )?;
        let embed = RowParams { rows: rows as u32, width: d as u32, in_rs: g2 as u32, ..Default::default() };
        let embed_groups = ((rows * d) as u32).div_ceil(ROW_THREADS);
        self.rows(
            &mut enc,
            &self.kernels.embed,
            embed,
            embed_groups,
            &[(1, &patch_out), (4, &h), (6, &self.class_embedding), (7, &self.position_embedding)],
        )?;
        self.layer_norm(&mut enc, &h, &x, &self.pre_layrnorm, rows, d, d, d)?;
        let scale = (hd as f64).powf(-0.5) as f32;
        for layer in &self.layers {
            self.layer_norm(&mut enc, &x, &h, &layer.ln1, rows, d, d, d)?;
            self.product(
                &mut enc,
                &plain(rows, 3 * d, d, BIAS),
                Operand::rows(&h, d),
                Operand::rows(&layer.qkv_w, 3 * d),
                Some(&layer.qkv_b),
                Operand::rows(&qkv, 3 * d),
            )?;
            // scores[image, head] (T × T) = scale · q (T × hd) · kᵀ, q and k read in place.
            let (img3, img1) = ((t * 3 * d) as u32, (t * d) as u32);
            let q = Operand { buf: &qkv, off: 0, rs: 3 * d as u32, cs: 1, outer: img3, inner: hd as u32 };
            let k_t = Operand { buf: &qkv, off: d as u32, rs: 1, cs: 3 * d as u32, outer: img3, inner: hd as u32 };
            let sc = Operand {
                buf: &scores,
                off: 0,
                rs: t as u32,
                cs: 1,
                outer: (heads * t * t) as u32,
                inner: (t * t) as u32,
            };
            let batched =
                |m: usize, n_: usize, k: usize, alpha: f32| Product { m, n: n_, k, outer: n, heads, alpha, flags: 0 };
            self.product(&mut enc, &batched(t, t, hd, scale), q, k_t, None, sc)?;
            let softmax =
                RowParams { rows: (n * heads * t) as u32, width: t as u32, in_rs: t as u32, ..Default::default() };
            self.rows(&mut enc, &self.kernels.softmax, softmax, (n * heads * t) as u32, &[(5, &scores)])?;
            // out[image, :, head] (T × hd) = scores (T × T) · v (T × hd).
            let v = Operand { buf: &qkv, off: 2 * d as u32, rs: 3 * d as u32, cs: 1, outer: img3, inner: hd as u32 };
            let o = Operand { buf: &attn, off: 0, rs: d as u32, cs: 1, outer: img1, inner: hd as u32 };
            self.product(&mut enc, &batched(t, hd, t, 1.0), sc, v, None, o)?;
            self.product(
                &mut enc,
                &plain(rows, d, d, BIAS | ACCUMULATE),
                Operand::rows(&attn, d),
                Operand::rows(&layer.out_w, d),
                Some(&layer.out_b),
                Operand::rows(&x, d),
            )?;
            self.layer_norm(&mut enc, &x, &h, &layer.ln2, rows, d, d, d)?;
            self.product(
                &mut enc,
                &plain(rows, f, d, BIAS | QUICK_GELU),
                Operand::rows(&h, d),
                Operand::rows(&layer.fc1_w, f),
                Some(&layer.fc1_b),
                Operand::rows(&mlp, f),
            )?;
            self.product(
                &mut enc,
                &plain(rows, d, f, BIAS | ACCUMULATE),
                Operand::rows(&mlp, f),
                Operand::rows(&layer.fc2_w, d),
                Some(&layer.fc2_b),
                Operand::rows(&x, d),
            )?;
        }
        // The class token of each image (row stride T·D) through the post-layernorm.
        self.layer_norm(&mut enc, &x, &pooled_rows, &self.post_layernorm_gpu, n, d, t * d, d)?;
        let out: Vec<f32> =
            crate::gpu::submit_and_read(&self.device, &self.queue, enc, &[(&x, 0, per[2]), (&pooled_rows, 0, per[8])])?;
        let (l, p) = out.split_at((per[2] / 4) as usize);
        last.extend_from_slice(l);
        pooled.extend_from_slice(p);
        Ok(())
    }

    #[allow(clippy::too_many_arguments)]
    fn layer_norm(
        &self,
        enc: &mut wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        dst: &wgpu::Buffer,
        norm: &(wgpu::Buffer, wgpu::Buffer),
        rows: usize,
        width: usize,
        in_rs: usize,
        out_rs: usize,
    ) -> Result<()> {
        let params = RowParams {
            rows: rows as u32,
            width: width as u32,
            in_rs: in_rs as u32,
            out_rs: out_rs as u32,
            eps: 1e-5,
            ..Default::default()
        };
        self.rows(enc, &self.kernels.layer_norm, params, rows as u32, &[(1, src), (2, &norm.0), (3, &norm.1), (4, dst)])
    }

    /// A clip_rows.wgsl kernel over `groups` workgroups (laid out 2-D past the adapter's
    /// per-dimension limit).
    fn rows(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        params: RowParams,
        groups: u32,
        buffers: &[(u32, &wgpu::Buffer)],
    ) -> Result<()> {
        if groups == 0 {
            return Ok(());
        }
        let x = groups.min(self.max_groups);
        let y = groups.div_ceil(x);
        self.dispatch(enc, pipeline, bytemuck::bytes_of(&RowParams { groups_x: x, ..params }), buffers, [x, y, 1])
    }

    fn product(
        &self,
        enc: &mut wgpu::CommandEncoder,
        s: &Product,
        a: Operand,
        b: Operand,
        bias: Option<&wgpu::Buffer>,
        c: Operand,
    ) -> Result<()> {
        let params = ProductParams {
            m: s.m as u32,
            n: s.n as u32,
            k: s.k as u32,
            heads: s.heads as u32,
            a_off: a.off,
            a_rs: a.rs,
            a_cs: a.cs,
            a_outer: a.outer,
            a_inner: a.inner,
            b_off: b.off,
            b_rs: b.rs,
            b_cs: b.cs,
            b_outer: b.outer,
            b_inner: b.inner,
            c_off: c.off,
            c_rs: c.rs,
            c_outer: c.outer,
            c_inner: c.inner,
            alpha: s.alpha,
            flags: s.flags,
        };
        let groups = [(s.n as u32).div_ceil(TILE), (s.m as u32).div_ceil(TILE), (s.outer * s.heads) as u32];
        let bias = bias.unwrap_or(&self.no_bias);
        self.dispatch(
            enc,
            &self.kernels.product,
            bytemuck::bytes_of(&params),
            &[(1, a.buf), (2, b.buf), (3, bias), (4, c.buf)],
            groups,
        )
    }

    fn dispatch(
        &self,
        enc: &mut wgpu::CommandEncoder,
        pipeline: &wgpu::ComputePipeline,
        params: &[u8],
        buffers: &[(u32, &wgpu::Buffer)],
        groups: [u32; 3],
    ) -> Result<()> {
        crate::gpu::dispatch(&self.device, enc, pipeline, (params, buffers), groups, ("GPU CLIP", self.max_groups))
    }
}
