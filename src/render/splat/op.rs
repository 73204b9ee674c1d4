//! The splatter as a candle op with a backward, so candle's autograd chains it with the
//! networks that regress Gaussians and with the losses on the rendered views.
//!
//! One packed input keeps it a single-argument op (candle's custom ops take at most three):
//! `params` is N × (11 + C) f32, the columns being mean (3), quaternion (w, x, y, z; 4),
//! linear scales (3), opacity (1, already in [0, 1]) and C features. Build it with
//! `Tensor::cat(&[means, quats, scales, opacities, features], 1)`, whose backward splits the
//! gradient again. The output is H × W × (C + 2): the C rendered channels, alpha, and the
//! expected depth.

use std::sync::Mutex;

use candle_core::{CpuStorage, CustomOp1, Layout, Shape, Tensor};

use super::backward::{render_view_bwd, render_view_recorded, ForwardState, ImageGrads};
use super::{Gaussians, SplatCamera, SplatImage, SplatSettings};

/// Columns before the features in the packed parameters.
pub const PARAM_FIXED: usize = 11;

/// One view of packed Gaussians (see the module documentation).
pub struct SplatRender {
    pub camera: SplatCamera,
    pub settings: SplatSettings,
    /// The forward's state, kept for the backward of this application.
    state: Mutex<Option<(ForwardState, SplatImage)>>,
}

impl SplatRender {
    pub fn new(camera: SplatCamera, settings: SplatSettings) -> Self {
        SplatRender { camera, settings, state: Mutex::new(None) }
    }
}

/// Renders packed Gaussians into one view, differentiably.
pub fn splat_render(params: &Tensor, camera: &SplatCamera, settings: &SplatSettings) -> candle_core::Result<Tensor> {
    params.apply_op1(SplatRender::new(*camera, settings.clone()))
}

/// Packed N × (11 + C) values → [`Gaussians`].
pub fn unpack(values: &[f32], cols: usize) -> candle_core::Result<Gaussians> {
    if cols <= PARAM_FIXED || !values.len().is_multiple_of(cols) {
        candle_core::bail!(
            "splat parameters need {PARAM_FIXED} columns (mean, quaternion, scales, opacity) and at least one \
             feature column; got {cols} columns"
        );
    }
    let ch = cols - PARAM_FIXED;
    let n = values.len() / cols;
    let mut g = Gaussians { channels: ch, ..Default::default() };
    g.features.reserve(n * ch);
    for row in values.chunks_exact(cols) {
        g.means.push([row[0], row[1], row[2]]);
        g.quats.push([row[3], row[4], row[5], row[6]]);
        g.scales.push([row[7], row[8], row[9]]);
        g.opacities.push(row[10]);
        g.features.extend_from_slice(&row[PARAM_FIXED..]);
    }
    Ok(g)
}

/// [`Gaussians`] → packed N × (11 + C) values.
pub fn pack(g: &Gaussians) -> Vec<f32> {
    let ch = g.channels;
    let mut out = Vec::with_capacity(g.len() * (PARAM_FIXED + ch));
    for i in 0..g.len() {
        out.extend_from_slice(&g.means[i]);
        out.extend_from_slice(&g.quats[i]);
        out.extend_from_slice(&g.scales[i]);
        out.push(g.opacities[i]);
        out.extend_from_slice(&g.features[i * ch..(i + 1) * ch]);
    }
    out
}

fn contiguous_f32<'a>(storage: &'a CpuStorage, layout: &Layout) -> candle_core::Result<&'a [f32]> {
    let data = storage.as_slice::<f32>().map_err(|_| candle_core::Error::Msg("splat parameters must be f32".into()))?;
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("splat parameters must be contiguous (call .contiguous() first)"),
    }
}

impl CustomOp1 for SplatRender {
    fn name(&self) -> &'static str {
        "splat-render"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let dims = layout.shape().dims();
        if dims.len() != 2 {
            candle_core::bail!("splat parameters must be N × (11 + C); got {} dimensions", dims.len());
        }
        let g = unpack(contiguous_f32(storage, layout)?, dims[1])?;
        let (img, state) = render_view_recorded(&g, &self.camera, &self.settings);
        let ch = img.channels;
        let px = (img.width * img.height) as usize;
        let mut out = Vec::with_capacity(px * (ch + 2));
        for p in 0..px {
            out.extend_from_slice(&img.colour[p * ch..(p + 1) * ch]);
            out.push(img.alpha[p]);
            out.push(img.depth[p]);
        }
        let shape = Shape::from((img.height as usize, img.width as usize, ch + 2));
        *self.state.lock().unwrap() = Some((state, img));
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let cols = arg.dim(1)?;
        let g = unpack(&arg.flatten_all()?.to_vec1::<f32>()?, cols)?;
        let ch = g.channels;
        // cpu_fwd of this application left its state here; it stays for any later backward.
        let guard = self.state.lock().unwrap();
        let Some((state, img)) = guard.as_ref() else {
            candle_core::bail!("splat-render: backward before forward");
        };
        let gr = grad_res.flatten_all()?.to_vec1::<f32>()?;
        let px = (img.width * img.height) as usize;
        let mut grads = ImageGrads {
            colour: Vec::with_capacity(px * ch),
            alpha: Vec::with_capacity(px),
            depth: Vec::with_capacity(px),
        };
        for p in gr.chunks_exact(ch + 2) {
            grads.colour.extend_from_slice(&p[..ch]);
            grads.alpha.push(p[ch]);
            grads.depth.push(p[ch + 1]);
        }
        let v = render_view_bwd(&g, &self.camera, &self.settings, state, img, &grads);
        let packed = pack(&Gaussians {
            means: v.means,
            quats: v.quats,
            scales: v.scales,
            opacities: v.opacities,
            features: v.features,
            channels: ch,
        });
        Ok(Some(Tensor::from_vec(packed, (g.len(), cols), arg.device())?))
    }
}
