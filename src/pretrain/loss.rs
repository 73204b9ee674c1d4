//! The pre-training image loss (supp. "Pre-training Loss"): λ1·L1 + λ2·L2 + λs·(1 − SSIM),
//! as candle ops so the gradient reaches the splatter and the network.
//!
//! SSIM is the 3DGS one that `crate::metrics::ssim` computes (11×11 Gaussian window,
//! σ = 1.5, zero padding of 5, C1 = 0.01², C2 = 0.03², mean over pixels and channels), here
//! as two separable zero-padded convolutions per statistic.

use candle_core::{DType, Result, Tensor, D};
use serde::{Deserialize, Serialize};

const WINDOW: usize = 11;
const SIGMA: f64 = 1.5;

/// Weights of the loss terms (`[pretrain.loss]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    pub l1: f64,
    pub l2: f64,
    pub ssim: f64,
    /// λf of the feature loss L2^f (`pretrain::feature`); the paper's full loss has 1. It
    /// needs the encode and targets stages and trains the fusion networks and the NeRF
    /// branch of `[fuse]` too; 0 (the default) trains the Gaussian branch on images alone.
    pub feature: f64,
}

impl Default for LossWeights {
    /// The paper's image terms unweighted, L1 + L2 + L_ssim (supp. Eq. "L_pretrain"), and no
    /// feature term (see `feature`).
    fn default() -> Self {
        LossWeights { l1: 1.0, l2: 1.0, ssim: 1.0, feature: 0.0 }
    }
}

/// The loss and its terms for one image pair.
pub struct ImageLoss {
    pub total: Tensor,
    pub l1: f64,
    pub l2: f64,
    pub ssim: f64,
}

fn window(dtype: DType, dev: &candle_core::Device) -> Result<Tensor> {
    let c = (WINDOW / 2) as f64;
    let w: Vec<f64> = (0..WINDOW).map(|i| (-((i as f64 - c).powi(2)) / (2.0 * SIGMA * SIGMA)).exp()).collect();
    let s: f64 = w.iter().sum();
    Tensor::from_vec(w.iter().map(|v| v / s).collect::<Vec<f64>>(), WINDOW, dev)?.to_dtype(dtype)
}

/// Zero-padded "same" Gaussian blur of planes P × 1 × H × W.
fn blur(x: &Tensor, k: &Tensor) -> Result<Tensor> {
    let r = WINDOW / 2;
    let kx = k.reshape((1, 1, 1, WINDOW))?;
    let ky = k.reshape((1, 1, WINDOW, 1))?;
    let x = x.pad_with_zeros(3, r, r)?.conv2d(&kx, 0, 1, 1, 1)?;
    x.pad_with_zeros(2, r, r)?.conv2d(&ky, 0, 1, 1, 1)
}

/// SSIM of two H × W × C images (a tensor scalar, differentiable in both).
pub fn ssim(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let (h, w, c) = a.dims3()?;
    let planes = |t: &Tensor| t.permute((2, 0, 1))?.reshape((c, 1, h, w));
    let (x, y) = (planes(a)?, planes(b)?);
    let k = window(a.dtype(), a.device())?;
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mu_x = blur(&x, &k)?;
    let mu_y = blur(&y, &k)?;
    let mu_xx = mu_x.sqr()?;
    let mu_yy = mu_y.sqr()?;
    let mu_xy = (&mu_x * &mu_y)?;
    let s_xx = (blur(&x.sqr()?, &k)? - &mu_xx)?;
    let s_yy = (blur(&y.sqr()?, &k)? - &mu_yy)?;
    let s_xy = (blur(&(&x * &y)?, &k)? - &mu_xy)?;
    let num = (((mu_xy * 2.0)? + c1)? * ((s_xy * 2.0)? + c2)?)?;
    let den = (((mu_xx + mu_yy)? + c1)? * ((s_xx + s_yy)? + c2)?)?;
    (num / den)?.mean_all()
}

/// λ1·L1 + λ2·L2 + λs·(1 − SSIM) between a rendered H × W × C image and its target.
pub fn image_loss(rendered: &Tensor, target: &Tensor, w: &LossWeights) -> Result<ImageLoss> {
    let diff = (rendered - target)?;
    let l1 = diff.abs()?.mean_all()?;
    let l2 = diff.sqr()?.mean_all()?;
    let s = ssim(rendered, target)?;
    let total = (((&l1 * w.l1)? + (&l2 * w.l2)?)? + ((s.neg()? + 1.0)? * w.ssim)?)?;
    let scalar = |t: &Tensor| -> Result<f64> { t.to_dtype(DType::F64)?.to_scalar::<f64>() };
    Ok(ImageLoss { l1: scalar(&l1)?, l2: scalar(&l2)?, ssim: scalar(&s)?, total })
}

/// The rendered colour channels of the splat op's H × W × (C + 2) output.
pub fn colour_channels(render: &Tensor, channels: usize) -> Result<Tensor> {
    render.narrow(D::Minus1, 0, channels)
}
