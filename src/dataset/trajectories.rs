//! Typed rows of the `trajectories` dataset, decoded and checked.

use std::path::Path;

use anyhow::{bail, Result};
use arrow::array::{
    Array, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray, UInt32Array, UInt8Array,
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
            bail!(
                "{}: intrinsics must be finite with positive focal lengths (fx {}, fy {}, cx {}, cy {})",
                at(),
                intr.fx,
                intr.fy,
                intr.cx,
                intr.cy
            );
        }
        let m = fsl_row_f32(c2w, r)?;
        if m.iter().any(|v| !v.is_finite()) {
            bail!("{}: c2w has a non-finite entry", at());
        }
        let rgb_row = rgb.value(r);
        let rgb_vals = rgb_row.as_any().downcast_ref::<UInt8Array>().expect("schema checked");
        let depth_row = depth.value(r);
        let depth_vals = depth_row.as_any().downcast_ref::<Float32Array>().expect("schema checked");
        let pixels = w as usize * h as usize;
        if rgb_vals.len() != pixels * 3 {
            bail!("{}: rgb has {} values, width x height x 3 = {}", at(), rgb_vals.len(), pixels * 3);
        }
        if depth_vals.len() != pixels {
            bail!("{}: depth has {} values, width x height = {}", at(), depth_vals.len(), pixels);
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

/// What later stages need of a step without its images: the agent, the candidate
/// waypoints and every view's camera.
#[derive(Debug, Clone)]
pub struct StepContext {
    pub episode_id: String,
    pub scene_id: String,
    pub split: String,
    pub step: u32,
    pub agent_position: [f64; 3],
    pub agent_heading: f64,
    pub candidates: Vec<crate::sim::Candidate>,
    /// (view, camera-to-world pose, intrinsics), by view.
    pub views: Vec<(u32, Pose, Intrinsics)>,
}

/// Reads the per-step context of a trajectories part, skipping the rgb and depth columns.
pub fn read_step_context(path: &Path) -> Result<Vec<StepContext>> {
    use arrow::array::StructArray;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ProjectionMask;

    let spec = super::spec("trajectories")?;
    let file = std::fs::File::open(path).map_err(|e| anyhow::anyhow!("opening {}: {e}", path.display()))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| anyhow::anyhow!("{}: not a readable Parquet file: {e}", path.display()))?;
    spec.check(builder.schema(), &path.display().to_string())?;
    let wanted = [
        "episode_id",
        "scene_id",
        "split",
        "step",
        "view",
        "c2w",
        "agent_position",
        "agent_heading",
        "fx",
        "fy",
        "cx",
        "cy",
        "width",
        "height",
        "candidates",
    ];
    let roots: Vec<usize> = wanted.iter().map(|n| builder.schema().index_of(n).expect("schema checked")).collect();
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder.with_projection(mask).with_batch_size(4096).build()?;
    let mut out: Vec<StepContext> = Vec::new();
    let mut row = 0usize;
    for batch in reader {
        let batch = batch?;
        let ids = column::<StringArray>(&batch, "episode_id", path)?;
        let scenes = column::<StringArray>(&batch, "scene_id", path)?;
        let splits = column::<StringArray>(&batch, "split", path)?;
        let steps = column::<UInt32Array>(&batch, "step", path)?;
        let views = column::<UInt32Array>(&batch, "view", path)?;
        let c2w = column::<FixedSizeListArray>(&batch, "c2w", path)?;
        let agent = column::<FixedSizeListArray>(&batch, "agent_position", path)?;
        let heading = column::<Float32Array>(&batch, "agent_heading", path)?;
        let (fx, fy) = (column::<Float32Array>(&batch, "fx", path)?, column::<Float32Array>(&batch, "fy", path)?);
        let (cx, cy) = (column::<Float32Array>(&batch, "cx", path)?, column::<Float32Array>(&batch, "cy", path)?);
        let (width, height) =
            (column::<UInt32Array>(&batch, "width", path)?, column::<UInt32Array>(&batch, "height", path)?);
        let cands = column::<ListArray>(&batch, "candidates", path)?;
        for r in 0..batch.num_rows() {
            let intr = Intrinsics {
                fx: fx.value(r) as f64,
                fy: fy.value(r) as f64,
                cx: cx.value(r) as f64,
                cy: cy.value(r) as f64,
                width: width.value(r),
                height: height.value(r),
            };
            let pose = Pose::from_row_major(&fsl_row_f32(c2w, r)?);
            let (id, step) = (ids.value(r), steps.value(r));
            let new_step = out.last().is_none_or(|s| s.episode_id != id || s.step != step);
            if new_step {
                let a = fsl_row_f32(agent, r)?;
                let list = cands.value(r);
                let st = list.as_any().downcast_ref::<StructArray>().expect("schema checked");
                let angle = st.column(0).as_any().downcast_ref::<Float32Array>().expect("schema checked");
                let dist = st.column(1).as_any().downcast_ref::<Float32Array>().expect("schema checked");
                let pos = st.column(2).as_any().downcast_ref::<FixedSizeListArray>().expect("schema checked");
                let mut candidates = Vec::new();
                for k in 0..st.len() {
                    let p = fsl_row_f32(pos, k)?;
                    candidates.push(crate::sim::Candidate {
                        angle: angle.value(k) as f64,
                        distance: dist.value(k) as f64,
                        position: [p[0] as f64, p[1] as f64, p[2] as f64],
                    });
                }
                if !heading.value(r).is_finite() || a.iter().any(|v| !v.is_finite()) {
                    bail!("{}: row {row}: agent pose is not finite", path.display());
                }
                out.push(StepContext {
                    episode_id: id.to_string(),
                    scene_id: scenes.value(r).to_string(),
                    split: splits.value(r).to_string(),
                    step,
                    agent_position: [a[0] as f64, a[1] as f64, a[2] as f64],
                    agent_heading: heading.value(r) as f64,
                    candidates,
                    views: Vec::new(),
                });
            }
            out.last_mut().expect("pushed").views.push((views.value(r), pose, intr));
            row += 1;
        }
    }
    Ok(out)
}
