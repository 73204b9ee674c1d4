//! CLIP's vision tower for inference, with fused element-wise work.
//!
//! The same layers, tensor names and arithmetic as candle-transformers'
//! `ClipVisionTransformer` (the reference forward, kept in [`super::clip`] and checked
//! against this one in `tests/clip.rs`), but the work between two matrix products is one
//! pass over memory ([`super::fused_ops`]):
//!
//! - q, k and v come from one matrix product, which starts from their biases;
//! - attention runs per image and head on q, k and v in place, with no head split or merge
//!   copies, and its softmax is one pass per row instead of five tensors (max, subtract,
//!   exp, sum, divide), with an exp that vectorises;
//! - fc1 starts from its bias and quick-GELU is one in-place pass instead of four;
//! - out_proj and fc2 add their bias and product onto the residual stream in place;
//! - layer norms are one vectorised pass per row (two-pass variance, as PyTorch).
//!
//! candle-transformers' layer spends about 30 % of its time on those passes and the
//! allocations behind them (BENCHMARKS.md). None of these ops has a backward pass: the
//! encoder is frozen (its features are targets and inputs, never trained), so autograd never
//! runs through it.

use candle_core::{IndexOp, Module, Tensor};
use candle_nn::VarBuilder;

use super::clip::ClipConfig;
use super::fused_ops::{AddProductAndBias, LayerNormRows, ProductPlusBias, QuickGelu, SelfAttention};

/// A layer norm's gain and bias (eps 1e-5, as CLIP).
pub(super) struct Norm {
    pub(super) gamma: Vec<f32>,
    pub(super) beta: Vec<f32>,
}

impl Norm {
    fn new(vb: VarBuilder, d: usize) -> candle_core::Result<Norm> {
        Ok(Norm { gamma: vb.get(d, "weight")?.to_vec1()?, beta: vb.get(d, "bias")?.to_vec1()? })
    }

    /// x: (…, D) contiguous.
    pub(super) fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.apply_op1_no_bwd(&LayerNormRows { gamma: &self.gamma, beta: &self.beta, eps: 1e-5 })
    }
}

/// The GPU tower ([`super::gpu_tower`]) uploads these same arrays.
pub(super) struct EncoderLayer {
    pub(super) layer_norm1: Norm,
    // Weights are stored transposed, (in, out) row-major: see `fused_ops::accumulate_product`.
    /// (D, 3·D): q_proj, k_proj and v_proj side by side, so one matrix product makes all three.
    pub(super) qkv_weight: Tensor,
    pub(super) qkv_bias: Vec<f32>,
    pub(super) out_weight: Tensor,
    pub(super) out_bias: Vec<f32>,
    pub(super) layer_norm2: Norm,
    pub(super) fc1_weight: Tensor,
    pub(super) fc1_bias: Vec<f32>,
    pub(super) fc2_weight: Tensor,
    pub(super) fc2_bias: Vec<f32>,
}

impl EncoderLayer {
    fn new(vb: VarBuilder, d: usize, f: usize) -> candle_core::Result<EncoderLayer> {
        let attn = vb.pp("self_attn");
        let (mut w, mut b) = (Vec::new(), Vec::new());
        for p in ["q_proj", "k_proj", "v_proj"] {
            w.push(attn.get((d, d), &format!("{p}.weight"))?);
            b.push(attn.get(d, &format!("{p}.bias"))?);
        }
        Ok(EncoderLayer {
            layer_norm1: Norm::new(vb.pp("layer_norm1"), d)?,
            qkv_weight: Tensor::cat(&w, 0)?.t()?.contiguous()?,
            qkv_bias: Tensor::cat(&b, 0)?.to_vec1()?,
            out_weight: attn.get((d, d), "out_proj.weight")?.t()?.contiguous()?,
            out_bias: attn.get(d, "out_proj.bias")?.to_vec1()?,
            layer_norm2: Norm::new(vb.pp("layer_norm2"), d)?,
            fc1_weight: vb.get((f, d), "mlp.fc1.weight")?.t()?.contiguous()?,
            fc1_bias: vb.get(f, "mlp.fc1.bias")?.to_vec1()?,
            fc2_weight: vb.get((d, f), "mlp.fc2.weight")?.t()?.contiguous()?,
            fc2_bias: vb.get(d, "mlp.fc2.bias")?.to_vec1()?,
        })
    }

    /// x: the (B·T, D) residual stream, updated in place (the caller owns it).
    fn forward(&self, x: &Tensor, tokens: usize, heads: usize) -> candle_core::Result<()> {
        let d = x.dim(1)?;
        let hd = d / heads;
        let h = self.layer_norm1.forward(x)?;
        let qkv = h.apply_op2_no_bwd(&self.qkv_weight, &ProductPlusBias { bias: &self.qkv_bias })?;
        let attention = SelfAttention { tokens, heads, scale: (hd as f64).powf(-0.5) as f32 };
        let attn = qkv.apply_op1_no_bwd(&attention)?;
        x.inplace_op3(&attn, &self.out_weight, &AddProductAndBias { bias: &self.out_bias })?;
        let h = self.layer_norm2.forward(x)?;
        let h = h.apply_op2_no_bwd(&self.fc1_weight, &ProductPlusBias { bias: &self.fc1_bias })?;
        h.inplace_op1(&QuickGelu)?;
        x.inplace_op3(&h, &self.fc2_weight, &AddProductAndBias { bias: &self.fc2_bias })?;
        Ok(())
    }
}

/// The vision tower (no projection): embeddings, pre-layernorm, the encoder layers, and the
/// post-layernorm of the class token. Reads the `vision_model.*` tensors under `vb`.
pub struct VisionTower {
    pub(super) patch_embedding: candle_nn::Conv2d,
    pub(super) class_embedding: Tensor,
    pub(super) position_embedding: Tensor,
    pub(super) pre_layrnorm: Norm,
    pub(super) layers: Vec<EncoderLayer>,
    pub(super) post_layernorm: Norm,
    pub(super) heads: usize,
}

impl VisionTower {
    pub fn new(vb: VarBuilder, c: &ClipConfig) -> candle_core::Result<VisionTower> {
        let (d, tokens) = (c.hidden, c.grid() * c.grid() + 1);
        let emb = vb.pp("embeddings");
        let conv = candle_nn::Conv2dConfig { stride: c.patch, ..Default::default() };
        let layers = (0..c.layers)
            .map(|l| EncoderLayer::new(vb.pp(format!("encoder.layers.{l}")), d, c.intermediate))
            .collect::<candle_core::Result<_>>()?;
        Ok(VisionTower {
            patch_embedding: candle_nn::conv2d_no_bias(3, d, c.patch, conv, emb.pp("patch_embedding"))?,
            class_embedding: emb.get(d, "class_embedding")?,
            position_embedding: emb.get((tokens, d), "position_embedding.weight")?,
            pre_layrnorm: Norm::new(vb.pp("pre_layrnorm"), d)?,
            layers,
            post_layernorm: Norm::new(vb.pp("post_layernorm"), d)?,
            heads: c.heads,
        })
    }

    /// (B, 3, S, S) normalised pixels → ((B, T, D) last-layer tokens, (B, D) pooled).
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<(Tensor, Tensor)> {
        let b = pixels.dim(0)?;
        let patches = self.patch_embedding.forward(pixels)?.flatten_from(2)?.transpose(1, 2)?;
        let d = self.class_embedding.dim(0)?;
        let class = self.class_embedding.reshape((1, 1, d))?.expand((b, 1, d))?;
        let x = Tensor::cat(&[class, patches], 1)?.broadcast_add(&self.position_embedding)?;
        let tokens = x.dim(1)?;
        // A fresh tensor that nothing else refers to: the layers update it in place.
        let x = self.pre_layrnorm.forward(&x.reshape((b * tokens, d))?)?;
        for layer in &self.layers {
            layer.forward(&x, tokens, self.heads)?;
        }
        let last = x.reshape((b, tokens, d))?;
        let pooled = self.post_layernorm(&last.i((.., 0, ..))?)?;
        Ok((last, pooled))
    }

    /// The post-layernorm over the last dimension of any (…, D) tensor.
    pub fn post_layernorm(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.post_layernorm.forward(&x.contiguous()?)
    }
}
