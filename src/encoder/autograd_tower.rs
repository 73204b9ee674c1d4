//! CLIP's vision tower with every op differentiable, for training through a frozen CLIP
//! (the pre-training feature loss: gradients reach the rendered image, not CLIP's weights).
//!
//! candle-transformers' `ClipVisionTransformer` cannot serve: its LayerNorms run candle-nn's
//! fused layer-norm op, which has no backward, so nothing before the first LayerNorm gets a
//! gradient. This is the same network (Hugging Face's `CLIPVisionModel`: patch convolution,
//! class token, position embeddings, pre-LayerNorm, pre-norm encoder layers with quick-GELU
//! MLPs, post-LayerNorm of the class token) written with ops that all have one: LayerNorm
//! from means, the composed softmax, sigmoid as 1 / (1 + e^−x). It reads the same tensors.
//! `tests/clip.rs` checks it against the reference forward and its gradient against finite
//! differences.

use std::collections::HashMap;

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;

use super::clip::ClipConfig;
use crate::layers::{layer_norm, linear, quick_gelu};

pub struct AutogradTower {
    config: ClipConfig,
    tensors: HashMap<String, Tensor>,
}

impl AutogradTower {
    /// The tensors under `vision_model.` of [`ClipConfig::tensor_shapes`], from `vb` (rooted
    /// at `vision_model`).
    pub fn new(vb: VarBuilder, config: &ClipConfig) -> Result<AutogradTower> {
        let mut tensors = HashMap::new();
        for (name, shape) in config.tensor_shapes() {
            if let Some(rest) = name.strip_prefix("vision_model.") {
                tensors.insert(rest.to_string(), vb.get(shape, rest)?);
            }
        }
        Ok(AutogradTower { config: config.clone(), tensors })
    }

    fn t(&self, name: &str) -> &Tensor {
        &self.tensors[name]
    }

    fn ln(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        layer_norm(x, self.t(&format!("{name}.weight")), self.t(&format!("{name}.bias")))
    }

    fn lin(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        linear(x, self.t(&format!("{name}.weight")), self.t(&format!("{name}.bias")))
    }

    /// (B, 3, image, image) normalised pixels → (last hidden state (B, 1 + G², hidden),
    /// post-layernorm class token (B, hidden)).
    pub fn forward(&self, pixels: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = &self.config;
        let (b, d) = (pixels.dim(0)?, c.hidden);
        let patches = pixels.conv2d(self.t("embeddings.patch_embedding.weight"), 0, c.patch, 1, 1)?;
        let patches = patches.flatten_from(2)?.transpose(1, 2)?; // (B, G², d)
        let class = self.t("embeddings.class_embedding").reshape((1, 1, d))?.broadcast_as((b, 1, d))?;
        let x = Tensor::cat(&[&class.contiguous()?, &patches.contiguous()?], 1)?
            .broadcast_add(self.t("embeddings.position_embedding.weight"))?;
        let mut x = self.ln(&x, "pre_layrnorm")?;
        let (heads, tokens) = (c.heads, x.dim(1)?);
        let dh = d / heads;
        let split = |t: Tensor| -> Result<Tensor> { t.reshape((b, tokens, heads, dh))?.transpose(1, 2)?.contiguous() };
        for l in 0..c.layers {
            let pre = format!("encoder.layers.{l}");
            let h = self.ln(&x, &format!("{pre}.layer_norm1"))?;
            let q = split((self.lin(&h, &format!("{pre}.self_attn.q_proj"))? * (dh as f64).powf(-0.5))?)?;
            let k = split(self.lin(&h, &format!("{pre}.self_attn.k_proj"))?)?;
            let v = split(self.lin(&h, &format!("{pre}.self_attn.v_proj"))?)?;
            let attn = candle_nn::ops::softmax(&q.matmul(&k.t()?)?, D::Minus1)?;
            let o = attn.matmul(&v)?.transpose(1, 2)?.reshape((b, tokens, d))?;
            x = (x + self.lin(&o, &format!("{pre}.self_attn.out_proj"))?)?;
            let h = self.ln(&x, &format!("{pre}.layer_norm2"))?;
            let h = quick_gelu(&self.lin(&h, &format!("{pre}.mlp.fc1"))?)?;
            x = (&x + self.lin(&h, &format!("{pre}.mlp.fc2"))?)?;
        }
        let pooled = self.ln(&x.narrow(1, 0, 1)?.squeeze(1)?, "post_layernorm")?;
        Ok((x, pooled))
    }

    pub fn post_layernorm(&self, x: &Tensor) -> Result<Tensor> {
        self.ln(x, "post_layernorm")
    }
}
