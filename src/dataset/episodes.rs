//! Typed rows of the `episodes` dataset, decoded and checked.

use std::path::Path;

use anyhow::{anyhow, bail, Result};
use arrow::array::{Array, FixedSizeListArray, Float32Array, ListArray, StringArray};

use super::{column, read_part};

/// An episode as the `episodes` dataset records it.
#[derive(Debug, Clone)]
pub struct EpisodeRow {
    pub episode_id: String,
    pub scene_id: String,
    pub split: String,
    pub reference_path: Vec<[f64; 3]>,
    pub start_heading: f64,
    /// Where the episode ends (the success radius is measured from here).
    pub goal_position: [f64; 3],
}

/// Reads the rows of an `episodes` part.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>> {
    let spec = super::spec("episodes")?;
    let mut out = Vec::new();
    for batch in read_part(path, spec)? {
        let ids = column::<StringArray>(&batch, "episode_id", path)?;
        let scenes = column::<StringArray>(&batch, "scene_id", path)?;
        let splits = column::<StringArray>(&batch, "split", path)?;
        let paths = column::<ListArray>(&batch, "reference_path", path)?;
        let headings = column::<Float32Array>(&batch, "start_heading", path)?;
        let goals = column::<FixedSizeListArray>(&batch, "goal_position", path)?;
        let goal_values = goals.values().as_any().downcast_ref::<Float32Array>().expect("schema checked");
        for r in 0..batch.num_rows() {
            let row = out.len();
            let pts = paths.value(r);
            let pts = pts
                .as_any()
                .downcast_ref::<FixedSizeListArray>()
                .ok_or_else(|| anyhow!("{}: row {row}: reference_path items are not [x, y, z]", path.display()))?;
            let vals = pts.values().as_any().downcast_ref::<Float32Array>().expect("schema checked");
            let reference_path: Vec<[f64; 3]> =
                vals.values().chunks(3).map(|c| [c[0] as f64, c[1] as f64, c[2] as f64]).collect();
            if reference_path.is_empty() {
                bail!("{}: row {row}: reference_path is empty", path.display());
            }
            let h = headings.value(r);
            if !h.is_finite() {
                bail!("{}: row {row}: start_heading is not finite", path.display());
            }
            let g = &goal_values.values()[3 * r..3 * r + 3];
            if g.iter().any(|v| !v.is_finite()) {
                bail!("{}: row {row}: goal_position is not finite", path.display());
            }
            out.push(EpisodeRow {
                episode_id: ids.value(r).to_string(),
                scene_id: scenes.value(r).to_string(),
                split: splits.value(r).to_string(),
                reference_path,
                start_heading: h as f64,
                goal_position: [g[0] as f64, g[1] as f64, g[2] as f64],
            });
        }
    }
    Ok(out)
}
