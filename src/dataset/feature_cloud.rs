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
        let cloud = FeatureCloudEpisodes::open(part)?.episode(episode)?.at_step(step);
        if cloud.is_empty() {
            bail!("{}: no feature-cloud rows of episode {episode} at or before step {step}", part.display());
        }
        Ok(cloud)
    }
}

const CLOUD_COLUMNS: [&str; 8] = ["episode_id", "step", "x", "y", "z", "theta", "scale", "feature"];

fn open_cloud_part(part: &Path) -> Result<super::io::PartReader> {
    open_part_columns(part, super::spec("feature_cloud")?, 1 << 14, Some(&CLOUD_COLUMNS))
}

/// The columns of one batch of a `feature_cloud` part.
struct CloudRows<'a> {
    ids: &'a StringArray,
    steps: &'a UInt32Array,
    xyz: [&'a Float32Array; 3],
    theta: &'a Float32Array,
    scale: &'a Float32Array,
    values: &'a Float32Array,
    width: usize,
}

impl<'a> CloudRows<'a> {
    fn new(batch: &'a arrow::array::RecordBatch, part: &Path) -> Result<CloudRows<'a>> {
        let f = |c: &str| column::<Float32Array>(batch, c, part);
        let feature = column::<FixedSizeListArray>(batch, "feature", part)?;
        let values = feature
            .values()
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or_else(|| anyhow::anyhow!("{}: column 'feature' does not hold float32 values", part.display()))?;
        Ok(CloudRows {
            ids: column::<StringArray>(batch, "episode_id", part)?,
            steps: column::<UInt32Array>(batch, "step", part)?,
            xyz: [f("x")?, f("y")?, f("z")?],
            theta: f("theta")?,
            scale: f("scale")?,
            values,
            width: feature.value_length() as usize,
        })
    }

    /// Appends row `r` (row `at` of the file) to `cloud`, checked.
    fn push_checked(&self, cloud: &mut FeatureCloud, r: usize, at: usize, part: &Path) -> Result<()> {
        if cloud.width == 0 {
            cloud.width = self.width;
        }
        let p = self.xyz.map(|c| c.value(r));
        let (theta, scale) = (self.theta.value(r), self.scale.value(r));
        let f = &self.values.values()[r * self.width..(r + 1) * self.width];
        if p.iter().any(|v| !v.is_finite()) || !theta.is_finite() {
            bail!("{}: row {at}: the point's position and direction must be finite", part.display());
        }
        if !(scale > 0.0 && scale.is_finite()) {
            bail!("{}: row {at}: scale {scale} is not a positive number", part.display());
        }
        if f.iter().any(|v| !v.is_finite()) {
            bail!("{}: row {at}: the feature holds a value that is not finite", part.display());
        }
        cloud.push(p, theta, scale, f);
        Ok(())
    }
}

/// The feature cloud of one episode, every step: M_t for any t without rereading the part.
#[derive(Debug, Clone, Default)]
pub struct EpisodeCloud {
    pub cloud: FeatureCloud,
    /// The step of each point.
    pub steps: Vec<u32>,
}

impl EpisodeCloud {
    /// M_t: the points of steps ≤ `step`, in file order.
    pub fn at_step(&self, step: u32) -> FeatureCloud {
        let mut out = FeatureCloud { width: self.cloud.width, ..FeatureCloud::default() };
        self.grow_to(&mut out, step);
        out
    }

    /// Grows `m`, M_t of an earlier step t (or empty), into M_step by appending the points of
    /// steps t < s ≤ `step`: what a stage walking the steps in order does instead of copying
    /// all of M at every step. The rows are sorted by step (the schema's sort key), so the
    /// points are in file order, as [`EpisodeCloud::at_step`] gives them.
    pub fn grow_to(&self, m: &mut FeatureCloud, step: u32) {
        for i in m.len()..self.steps.len() {
            if self.steps[i] > step {
                break;
            }
            m.push(self.cloud.xyz[i], self.cloud.theta[i], self.cloud.scale[i], self.cloud.feature(i));
        }
    }
}

/// Reads a `feature_cloud` part once, front to back, one episode at a time: a stage that
/// walks its main input episode by episode (in the same episode_id order) asks for each in
/// turn, and memory holds one episode's cloud, not the part's.
pub struct FeatureCloudEpisodes {
    part: std::path::PathBuf,
    reader: super::io::PartReader,
    /// The rest of the batch being read, and the file row of its first row.
    pending: Option<(arrow::array::RecordBatch, usize)>,
    row: usize,
    last: Option<String>,
}

impl FeatureCloudEpisodes {
    pub fn open(part: &Path) -> Result<FeatureCloudEpisodes> {
        Ok(FeatureCloudEpisodes {
            part: part.to_path_buf(),
            reader: open_cloud_part(part)?,
            pending: None,
            row: 0,
            last: None,
        })
    }

    /// The rows of `episode`, skipping earlier episodes. Episodes must be asked for in
    /// ascending episode_id order (the order of every part); an episode with no rows gives
    /// an empty cloud.
    pub fn episode(&mut self, episode: &str) -> Result<EpisodeCloud> {
        if self.last.as_deref().is_some_and(|l| episode <= l) {
            bail!(
                "{}: episode {episode} was asked for after {} (episodes must come in ascending order)",
                self.part.display(),
                self.last.as_deref().unwrap_or_default()
            );
        }
        self.last = Some(episode.to_string());
        let mut out = EpisodeCloud::default();
        loop {
            let (batch, first) = match self.pending.take() {
                Some(b) => b,
                None => match self.reader.next() {
                    Some(b) => {
                        let b = b?;
                        let first = self.row;
                        self.row += b.num_rows();
                        (b, first)
                    }
                    None => return Ok(out),
                },
            };
            let rows = CloudRows::new(&batch, &self.part)?;
            let mut r = 0;
            while r < batch.num_rows() && rows.ids.value(r) < episode {
                r += 1;
            }
            while r < batch.num_rows() && rows.ids.value(r) == episode {
                let step = rows.steps.value(r);
                if out.steps.last().is_some_and(|&s| step < s) {
                    // M_t is a prefix of the episode's rows (EpisodeCloud::grow_to).
                    bail!(
                        "{}: row {}: rows are not sorted by step within episode {episode}",
                        self.part.display(),
                        first + r
                    );
                }
                rows.push_checked(&mut out.cloud, r, first + r, &self.part)?;
                out.steps.push(step);
                r += 1;
            }
            if r < batch.num_rows() {
                // A later episode starts here: keep the rest for the next call.
                self.pending = Some((batch.slice(r, batch.num_rows() - r), first + r));
                return Ok(out);
            }
        }
    }
}

/// M_t step by step, for a stage that walks its main input episode by episode and step by
/// step in order: the part read one episode at a time ([`FeatureCloudEpisodes`]) and each
/// episode's M_t grown in place ([`EpisodeCloud::grow_to`]) instead of copied at every step.
pub struct StepClouds {
    episodes: FeatureCloudEpisodes,
    /// The episode being walked: its whole cloud, M_t of the last step asked for, that step.
    current: Option<(String, EpisodeCloud, FeatureCloud, u32)>,
}

impl StepClouds {
    pub fn open(part: &Path) -> Result<StepClouds> {
        Ok(StepClouds { episodes: FeatureCloudEpisodes::open(part)?, current: None })
    }

    /// M_t of step `step` of `episode` (empty when the episode has no rows that early).
    /// Episodes come in ascending episode_id order, an episode's steps in ascending order.
    pub fn at(&mut self, episode: &str, step: u32) -> Result<&FeatureCloud> {
        if self.current.as_ref().is_none_or(|(e, ..)| e != episode) {
            let whole = self.episodes.episode(episode)?;
            let m = FeatureCloud { width: whole.cloud.width, ..FeatureCloud::default() };
            self.current = Some((episode.to_string(), whole, m, step));
        }
        let (_, whole, m, last) = self.current.as_mut().expect("just read");
        if step < *last {
            bail!(
                "{}: episode {episode}: step {step} asked for after step {last} (M_t only grows)",
                self.episodes.part.display()
            );
        }
        *last = step;
        whole.grow_to(m, step);
        Ok(m)
    }
}
