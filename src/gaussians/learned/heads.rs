//! The Gaussian heads of paper Eq. 6: three small MLPs (Linear → SiLU → Linear) on the
//! descriptor, each with its activation: rotation = normalise(H_r) (a unit quaternion w, x, y, z),
//! scale = exp(H_s) clamped to [scale_min, scale_max], opacity = sigmoid(H_o).
//!
//! PFGS uses the same three heads (`Regressor`: Conv1d 16 → 8, LeakyReLU, Conv1d), with
//! softplus(β = 100) for the scale; we follow the UnitedVLN text (exp) as the design brief does.

use anyhow::{bail, Result};
use candle_core::{Tensor, D};
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

/// The heads' settings (`[model.heads]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeadsConfig {
    /// Hidden width of each head (PFGS: 8).
    pub hidden: usize,
    /// Smallest linear scale in metres.
    pub scale_min: f32,
    /// Largest linear scale in metres.
    pub scale_max: f32,
}

impl Default for HeadsConfig {
    /// The scale range is the analytic initialiser's.
    fn default() -> Self {
        HeadsConfig { hidden: 16, scale_min: 0.005, scale_max: 0.2 }
    }
}

impl HeadsConfig {
    pub fn validate(&self) -> Result<()> {
        if self.hidden == 0 {
            bail!("model.heads.hidden must be at least 1");
        }
        if !(self.scale_min > 0.0 && self.scale_min < self.scale_max && self.scale_max.is_finite()) {
            bail!(
                "model.heads: scale_min ({}) and scale_max ({}) must satisfy 0 < scale_min < scale_max",
                self.scale_min,
                self.scale_max
            );
        }
        Ok(())
    }

    /// Every tensor of the heads with its shape (names under `heads.`), for descriptor width `d`.
    pub fn tensor_shapes(&self, d: usize) -> Vec<(String, Vec<usize>)> {
        let mut t = Vec::new();
        for (name, out) in HEADS {
            t.push((format!("heads.{name}.fc1.weight"), vec![self.hidden, d]));
            t.push((format!("heads.{name}.fc1.bias"), vec![self.hidden]));
            t.push((format!("heads.{name}.fc2.weight"), vec![out, self.hidden]));
            t.push((format!("heads.{name}.fc2.bias"), vec![out]));
        }
        t
    }
}

/// The heads and their raw output widths, in tensor order.
pub const HEADS: [(&str, usize); 3] = [("rotation", 4), ("scale", 3), ("opacity", 1)];

/// Linear → SiLU → Linear.
#[derive(Debug, Clone)]
struct Head {
    fc1: Linear,
    fc2: Linear,
}

impl Head {
    fn new(d: usize, hidden: usize, out: usize, vb: VarBuilder) -> Result<Head> {
        Ok(Head {
            fc1: candle_nn::linear(d, hidden, vb.pp("fc1"))?,
            fc2: candle_nn::linear(hidden, out, vb.pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.fc2.forward(&candle_nn::ops::silu(&self.fc1.forward(x)?)?)?)
    }
}

/// The three heads.
#[derive(Debug, Clone)]
pub struct Heads {
    pub config: HeadsConfig,
    rotation: Head,
    scale: Head,
    opacity: Head,
}

/// Activated head outputs, one row per point.
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// (N, 4) unit quaternions (w, x, y, z).
    pub quats: Tensor,
    /// (N, 3) linear scales in [scale_min, scale_max].
    pub scales: Tensor,
    /// (N, 1) opacities in (0, 1).
    pub opacities: Tensor,
}

impl Heads {
    /// Builds the heads on `vb` (tensors under `heads.`; pass the root builder).
    pub fn new(d: usize, config: &HeadsConfig, vb: VarBuilder) -> Result<Heads> {
        config.validate()?;
        let vb = vb.pp("heads");
        let h = config.hidden;
        Ok(Heads {
            config: config.clone(),
            rotation: Head::new(d, h, 4, vb.pp("rotation"))?,
            scale: Head::new(d, h, 3, vb.pp("scale"))?,
            opacity: Head::new(d, h, 1, vb.pp("opacity"))?,
        })
    }

    /// (N, D) descriptors → activated rotation, scale and opacity.
    pub fn forward(&self, descriptor: &Tensor) -> Result<HeadOutput> {
        Ok(HeadOutput {
            quats: normalise_quaternions(&self.rotation.forward(descriptor)?)?,
            scales: activate_scales(&self.scale.forward(descriptor)?, self.config.scale_min, self.config.scale_max)?,
            opacities: activate_opacities(&self.opacity.forward(descriptor)?)?,
        })
    }
}

/// normalise(H_r): rows divided by their length. Rows are first divided by their largest
/// magnitude so that squaring cannot overflow (f32::MAX inputs stay finite), which leaves the
/// direction unchanged; an all-zero row (no direction to keep) becomes the identity rotation
/// (1, 0, 0, 0). Every output row is a unit quaternion for finite inputs.
pub fn normalise_quaternions(raw: &Tensor) -> Result<Tensor> {
    let (n, c) = raw.dims2()?;
    if c != 4 {
        bail!("quaternions must be N × 4; got N × {c}");
    }
    let largest = raw.abs()?.max_keepdim(D::Minus1)?;
    let degenerate = largest.lt(f32::MIN_POSITIVE as f64)?;
    let identity = Tensor::from_slice(&[1f32, 0.0, 0.0, 0.0], (1, 4), raw.device())?
        .to_dtype(raw.dtype())?
        .broadcast_as((n, 4))?
        .contiguous()?;
    let safe_largest = degenerate.where_cond(&largest.ones_like()?, &largest)?;
    let scaled = raw.broadcast_div(&safe_largest)?;
    let scaled = degenerate.broadcast_as((n, 4))?.contiguous()?.where_cond(&identity, &scaled)?;
    let norm = scaled.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
    Ok(scaled.broadcast_div(&norm)?)
}

/// exp(H_s) clamped to [min, max]. The raw values are first limited to [ln min − 1, ln max + 1]
/// so that exp never overflows (an infinite exp would make the gradient NaN); outside that
/// band the clamp below gives the same values and no gradient either way.
pub fn activate_scales(raw: &Tensor, min: f32, max: f32) -> Result<Tensor> {
    let (lo, hi) = ((min as f64).ln() - 1.0, (max as f64).ln() + 1.0);
    Ok(raw.clamp(lo, hi)?.exp()?.clamp(min as f64, max as f64)?)
}

/// Raw opacities are limited to ±[`OPACITY_LOGIT_LIMIT`] before the sigmoid, so the result is
/// strictly inside (0, 1) in f32 (sigmoid(17) already rounds to 1.0).
pub const OPACITY_LOGIT_LIMIT: f64 = 15.0;

/// sigmoid(H_o), strictly in (0, 1).
pub fn activate_opacities(raw: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::sigmoid(&raw.clamp(-OPACITY_LOGIT_LIMIT, OPACITY_LOGIT_LIMIT)?)?)
}
