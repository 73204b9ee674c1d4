//! Typed rows of the `trajectories` dataset, decoded and checked.

use std::path::Path;

use anyhow::{bail, Result};
use arrow::array::{
    Array, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray, UInt32Array,
    UInt8Array,
};

use super::arrays::fsl_row_f32;
use super::io::column;
use crate::geometry::{Intrinsics, Pose};

/// One view of one step.
#[derive(Debug, Clone)]
pub struct ViewRow {
    pub episode_id: String,
    pub step: u32,
    pub view: u32,
    pub pose: Pose,
    pub intrinsics: Intrinsics,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

/// Decodes the rows of a batch; `first_row` is the batch's first row number in `file`, so
/// errors point at the right row.
pub fn decode_views(batch: &RecordBatch, file: &Path, first_row: usize) -> Result<Vec<ViewRow>> {
    let ids = column::<StringArray>(batch, "episode_id", file)?;
    let steps = column::<UInt32Array>(batch, "step", file)?;
    let views = column::<UInt32Array>(batch, "view", file)?;
    let c2w = column::<FixedSizeListArray>(batch, "c2w", file)?;
    let fx = column::<Float32Array>(batch, "fx", file)?;
    let fy = column::<Float32Array>(batch, "fy", file)?;
    let cx = column::<Float32Array>(batch, "cx", file)?;
    let cy = column::<Float32Array>(batch, "cy", file)?;
    let width = column::<UInt32Array>(batch, "width", file)?;
    let height = column::<UInt32Array>(batch, "height", file)?;
    let rgb = column::<ListArray>(batch, "rgb", file)?;
    let depth = column::<ListArray>(batch, "depth", file)?;
    let mut out = Vec::with_capacity(batch.num_rows());
    for r in 0..batch.num_rows() {
        let row = first_row + r;
        let at = || format!("{}: row {row}", file.display());
        let (w, h) = (width.value(r), height.value(r));
        if w == 0 || h == 0 {
            bail!("{}: width and height must be positive (got {w}x{h})", at());
        }
        let intr = Intrinsics {
            fx: fx.value(r) as f64,
            fy: fy.value(r) as f64,
            cx: cx.value(r) as f64,
            cy: cy.value(r) as f64,
            width: w,
            height: h,
        };
        if !(intr.fx.is_finite()
            && intr.fx > 0.0
            && intr.fy.is_finite()
            && intr.fy > 0.0
            && intr.cx.is_finite()
            && intr.cy.is_finite())
        {
            bail!("{}: intrinsics must be finite with positive focal lengths (fx {}, fy {}, cx {}, cy {})", at(), intr.fx, intr.fy, intr.cx, intr.cy);
        }
        let m = fsl_row_f32(c2w, r)?;
        if m.iter().any(|v| !v.is_finite()) {
            bail!("{}: c2w has a non-finite entry", at());
        }
        let rgb_row = rgb.value(r);
        let rgb_vals = rgb_row
            .as_any()
            .downcast_ref::<UInt8Array>()
            .expect("schema checked");
        let depth_row = depth.value(r);
        let depth_vals = depth_row
            .as_any()
            .downcast_ref::<Float32Array>()
            .expect("schema checked");
        let pixels = w as usize * h as usize;
        if rgb_vals.len() != pixels * 3 {
            bail!(
                "{}: rgb has {} values, width x height x 3 = {}",
                at(),
                rgb_vals.len(),
                pixels * 3
            );
        }
        if depth_vals.len() != pixels {
            bail!(
                "{}: depth has {} values, width x height = {}",
                at(),
                depth_vals.len(),
                pixels
            );
        }
        out.push(ViewRow {
            episode_id: ids.value(r).to_string(),
            step: steps.value(r),
            view: views.value(r),
            pose: Pose::from_row_major(&m),
            intrinsics: intr,
            rgb: rgb_vals.values().to_vec(),
            depth: depth_vals.values().to_vec(),
        });
    }
    Ok(out)
}
