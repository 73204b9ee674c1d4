//! Rows of the `gaussians` dataset decoded into the splatter's [`Gaussians`], checked.

use std::path::Path;

use anyhow::{bail, Result};
use arrow::array::{Array, FixedSizeListArray, Float32Array, RecordBatch};

use super::column;
use crate::render::splat::Gaussians;

/// Decodes `gaussians` rows into the renderer's layout (colour as 3 channels).
pub fn decode_gaussians(batch: &RecordBatch, file: &Path) -> Result<Gaussians> {
    let mean = column::<FixedSizeListArray>(batch, "mean", file)?;
    let quat = column::<FixedSizeListArray>(batch, "quat", file)?;
    let scale = column::<FixedSizeListArray>(batch, "scale", file)?;
    let opacity = column::<Float32Array>(batch, "opacity", file)?;
    let colour = column::<FixedSizeListArray>(batch, "rgb", file)?;
    let values = |a: &FixedSizeListArray| -> Vec<f32> {
        a.values().as_any().downcast_ref::<Float32Array>().expect("schema checked").values().to_vec()
    };
    let (m, q, s, c) = (values(mean), values(quat), values(scale), values(colour));
    let n = batch.num_rows();
    let g = Gaussians {
        means: (0..n).map(|i| [m[3 * i], m[3 * i + 1], m[3 * i + 2]]).collect(),
        quats: (0..n).map(|i| [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]]).collect(),
        scales: (0..n).map(|i| [s[3 * i], s[3 * i + 1], s[3 * i + 2]]).collect(),
        opacities: opacity.values().to_vec(),
        features: c,
        channels: 3,
    };
    for i in 0..n {
        let bad = g.means[i].iter().chain(&g.scales[i]).chain(&g.quats[i]).any(|v| !v.is_finite())
            || g.scales[i].iter().any(|&v| v <= 0.0)
            || !(g.opacities[i] > 0.0 && g.opacities[i] <= 1.0)
            || g.quats[i].iter().all(|&v| v == 0.0);
        if bad {
            bail!("{}: row {i} of its batch: a Gaussian needs a finite mean, positive scales, a non-zero quaternion and opacity in (0, 1]", file.display());
        }
    }
    Ok(g)
}
