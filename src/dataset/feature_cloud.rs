//! Rows of the `feature_cloud` dataset decoded into the feature cloud M_t of one episode
//! at one step (paper Eq. 3: the union of the episode's rows with step ≤ t), checked.

use std::path::Path;

use anyhow::{bail, Result};
use arrow::array::{Array, FixedSizeListArray, Float32Array, StringArray, UInt32Array};

use super::{column, open_part_columns};

/// The feature cloud M: one point per CLIP patch, column-wise.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FeatureCloud {
    /// World position (Habitat frame).
    pub xyz: Vec<[f32; 3]>,
    /// Direction θ: the world yaw (Habitat heading, radians) of the ray the patch was seen along.
    pub theta: Vec<f32>,
    /// Scale s = tan(HFOV/2)·d / W′ (supp. A.1), metres.
    pub scale: Vec<f32>,
    /// Row-major `len() × width` patch features.
    pub features: Vec<f32>,
    pub width: usize,
}

impl FeatureCloud {
    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    pub fn feature(&self, i: usize) -> &[f32] {
        &self.features[i * self.width..(i + 1) * self.width]
    }

    /// Appends one point; `feature` must be `width` long.
    pub fn push(&mut self, xyz: [f32; 3], theta: f32, scale: f32, feature: &[f32]) {
        assert_eq!(feature.len(), self.width, "a feature-cloud point needs {} feature values", self.width);
        self.xyz.push(xyz);
        self.theta.push(theta);
        self.scale.push(scale);
        self.features.extend_from_slice(feature);
    }

    /// M_t of `episode` in a `feature_cloud` part: every row of the episode with step ≤
    /// `step`, in file order. Rows with a non-finite position, direction or feature, or a
    /// scale that is not positive, are errors naming the file and row.
    pub fn read_episode(part: &Path, episode: &str, step: u32) -> Result<FeatureCloud> {
        let spec = super::spec("feature_cloud")?;
        let wanted = ["episode_id", "step", "x", "y", "z", "theta", "scale", "feature"];
        let reader = open_part_columns(part, spec, 1 << 14, Some(&wanted))?;
        let mut cloud = FeatureCloud::default();
        let mut row = 0usize;
        for batch in reader {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", part)?;
            let steps = column::<UInt32Array>(&batch, "step", part)?;
            let [x, y, z, theta, scale] =
                ["x", "y", "z", "theta", "scale"].map(|c| column::<Float32Array>(&batch, c, part));
            let (x, y, z, theta, scale) = (x?, y?, z?, theta?, scale?);
            let feature = column::<FixedSizeListArray>(&batch, "feature", part)?;
            let width = feature.value_length() as usize;
            if cloud.width == 0 {
                cloud.width = width;
            }
            let values =
                feature.values().as_any().downcast_ref::<Float32Array>().ok_or_else(|| {
                    anyhow::anyhow!("{}: column 'feature' does not hold float32 values", part.display())
                })?;
            for r in 0..batch.num_rows() {
                let at = row + r;
                if ids.value(r) != episode || steps.value(r) > step {
                    continue;
                }
                let p = [x.value(r), y.value(r), z.value(r)];
                let f = &values.values()[r * width..(r + 1) * width];
                if p.iter().any(|v| !v.is_finite()) || !theta.value(r).is_finite() {
                    bail!("{}: row {at}: the point's position and direction must be finite", part.display());
                }
                if !(scale.value(r) > 0.0 && scale.value(r).is_finite()) {
                    bail!("{}: row {at}: scale {} is not a positive number", part.display(), scale.value(r));
                }
                if f.iter().any(|v| !v.is_finite()) {
                    bail!("{}: row {at}: the feature holds a value that is not finite", part.display());
                }
                cloud.push(p, theta.value(r), scale.value(r), f);
            }
            row += batch.num_rows();
        }
        if cloud.is_empty() {
            bail!("{}: no feature-cloud rows of episode {episode} at or before step {step}", part.display());
        }
        Ok(cloud)
    }
}
