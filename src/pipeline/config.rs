//! The pipeline TOML: output root, stages, shards, threads, and each stage's parameters.
//! Unknown keys are errors; values are checked with messages that name the key.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::geometry::Intrinsics;
use crate::sim::{EpisodeParams, HouseParams, Rig};

/// Network sizes and counts that must be at least 1: the first that is 0 is an error naming
/// it as `section.name`.
pub fn at_least_one(section: &str, values: &[(&str, usize)]) -> Result<()> {
    match values.iter().find(|(_, v)| *v == 0) {
        Some((name, _)) => bail!("{section}.{name} must be at least 1"),
        None => Ok(()),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StageName {
    Episodes,
    Simulate,
    Project,
    Stq,
    Gaussians,
    Render,
    Quality,
    Encode,
    Targets,
    Fuse,
}

impl StageName {
    pub fn as_str(&self) -> &'static str {
        match self {
            StageName::Episodes => "episodes",
            StageName::Simulate => "simulate",
            StageName::Project => "project",
            StageName::Stq => "stq",
            StageName::Gaussians => "gaussians",
            StageName::Render => "render",
            StageName::Quality => "quality",
            StageName::Encode => "encode",
            StageName::Targets => "targets",
            StageName::Fuse => "fuse",
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineConfig {
    pub pipeline: PipelineSection,
    #[serde(default)]
    pub camera: CameraConfig,
    #[serde(default)]
    pub simulator: SimulatorConfig,
    #[serde(default)]
    pub world: WorldConfig,
    #[serde(default)]
    pub vlnce: VlnceConfig,
    #[serde(default)]
    pub capture: CaptureConfig,
    #[serde(default)]
    pub project: ProjectConfig,
    #[serde(default)]
    pub stq: crate::stq::StqParams,
    #[serde(default)]
    pub gaussians: crate::gaussians::GaussiansConfig,
    #[serde(default)]
    pub render: crate::stages::render::RenderConfig,
    #[serde(default)]
    pub encoder: crate::stages::encode::EncoderSettings,
    #[serde(default)]
    pub fuse: crate::stages::fuse::FuseConfig,
    /// `unitedvln pretrain` (not a stage: no dataset depends on it).
    #[serde(default)]
    pub pretrain: crate::pretrain::PretrainConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineSection {
    pub name: String,
    /// Output root; `--out` overrides it. Relative paths are taken from the working directory.
    pub out: PathBuf,
    pub stages: Vec<StageName>,
    /// Number of shards every dataset is split into.
    #[serde(default = "one")]
    pub shards: i64,
    /// Worker threads; 0 = RAYON_NUM_THREADS or all cores.
    #[serde(default)]
    pub threads: i64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub width: i64,
    pub height: i64,
    pub hfov_deg: f64,
    pub views: i64,
    /// Camera height above the agent's floor position, metres.
    pub camera_height: f64,
    /// Depth beyond this reads 0 (no measurement), metres.
    pub max_depth: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { width: 224, height: 224, hfov_deg: 90.0, views: 12, camera_height: 1.25, max_depth: 10.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimulatorConfig {
    pub seed: u64,
    pub scenes: i64,
    pub episodes_per_scene: i64,
    pub max_steps: i64,
    pub split: String,
    pub rooms_min: i64,
    pub rooms_max: i64,
    pub furniture_min: i64,
    pub furniture_max: i64,
    pub agent_radius: f64,
    pub nav_cell: f64,
    pub goal_radius: f64,
    pub candidate_min: f64,
    pub candidate_max: f64,
}

impl Default for SimulatorConfig {
    fn default() -> Self {
        SimulatorConfig {
            seed: 0,
            scenes: 2,
            episodes_per_scene: 3,
            max_steps: 10,
            split: "train".into(),
            rooms_min: 3,
            rooms_max: 5,
            furniture_min: 2,
            furniture_max: 4,
            agent_radius: 0.18,
            nav_cell: 0.1,
            goal_radius: 3.0,
            candidate_min: 0.25,
            candidate_max: 3.0,
        }
    }
}

/// Where observations come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// The embedded simulator's procedural houses (`[simulator]`).
    Simulator,
    /// Triangle-mesh scenes (GLB, PLY, OBJ) under `world.scenes_dir`, with VLN-CE episode
    /// files (`[vlnce]`).
    Mesh,
    /// A posed RGB-D capture (`[capture]`): one episode whose steps are its frames.
    Capture,
}

/// A posed RGB-D capture: nerfstudio `transforms.json` or a 7-Scenes / BundleFusion folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureConfig {
    /// `transforms.json`, a folder holding one, or a folder of `frame-*.pose.txt` files.
    pub path: PathBuf,
    /// Hold out frames N−1, 2N−1, … (0-based): not projected, rendered as targets with their
    /// own photos as ground truth. 0 holds out none.
    pub holdout_every: i64,
    /// Metres per raw depth unit; 0 = the file's `depth_unit_scale_factor`, else millimetres.
    pub depth_scale: f64,
    /// A raw depth value that means no measurement besides 0 (7-Scenes: 65535); -1 = none.
    pub invalid_depth: i64,
    /// fx, fy, cx, cy, width, height for layouts without intrinsics (7-Scenes: 585, 585,
    /// 320, 240, 640, 480); empty = from the files.
    pub intrinsics: Vec<f64>,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        CaptureConfig {
            path: PathBuf::from("capture"),
            holdout_every: 0,
            depth_scale: 0.0,
            invalid_depth: 65535,
            intrinsics: Vec::new(),
        }
    }
}

/// The frame of a mesh file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UpAxisChoice {
    /// z up for `mp3d/` scene ids (Matterport3D GLBs), y up otherwise.
    Auto,
    Y,
    Z,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MissingScenes {
    /// An episode whose scene file is missing is an error naming both.
    Error,
    /// Such episodes are left out and counted in the stage's stats.
    Skip,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    pub kind: WorldKind,
    /// Mesh worlds: a scene id (`mp3d/<scan>/<scan>.glb`) names the file
    /// `scenes_dir/<scene id>`, habitat's `data/scene_datasets` layout. Relative paths are
    /// taken from the working directory.
    pub scenes_dir: PathBuf,
    pub up_axis: UpAxisChoice,
    /// Agent height for head room on the nav grid, metres (VLN-CE: 0.88).
    pub agent_height: f64,
    /// Clearance the agent keeps from walls, metres (VLN-CE: 0.1).
    pub agent_radius: f64,
    /// Nav grid cell, metres (habitat's navmesh cell: 0.05).
    pub nav_cell: f64,
    /// Steepest walkable floor, degrees (habitat: 45).
    pub max_slope_deg: f64,
    /// Highest step between neighbouring floor cells, metres (habitat's agent_max_climb: 0.2).
    pub step_height: f64,
    pub missing_scenes: MissingScenes,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            kind: WorldKind::Simulator,
            scenes_dir: PathBuf::from("data/scene_datasets"),
            up_axis: UpAxisChoice::Auto,
            agent_height: 0.88,
            agent_radius: 0.1,
            nav_cell: 0.05,
            max_slope_deg: 45.0,
            step_height: 0.2,
            missing_scenes: MissingScenes::Error,
        }
    }
}

/// VLN-CE episode files (R2R-CE, RxR-CE) for mesh worlds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VlnceConfig {
    /// The dataset folder (`data/datasets/R2R_VLNCE_v1-3_preprocessed`, holding
    /// `{split}/{split}.json.gz`) or one episode file.
    pub path: PathBuf,
    pub splits: Vec<String>,
    /// Scans to keep (`17DRP5sb8fy` or a whole scene id); empty keeps all.
    pub scenes: Vec<String>,
    /// Episodes to keep per split, in file order; 0 keeps all.
    pub limit: i64,
}

impl Default for VlnceConfig {
    fn default() -> Self {
        VlnceConfig {
            path: PathBuf::from("data/datasets/R2R_VLNCE_v1-3_preprocessed"),
            splits: vec!["val_unseen".into()],
            scenes: Vec::new(),
            limit: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProjectConfig {
    /// Voxel edge in metres for downsampling each step's points; 0 keeps every point.
    pub voxel_size: f64,
}

impl Default for ProjectConfig {
    fn default() -> Self {
        ProjectConfig { voxel_size: 0.0 }
    }
}

fn one() -> i64 {
    1
}

impl PipelineConfig {
    /// Reads and checks a pipeline file; errors name the file and the key.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading pipeline {}", path.display()))?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let cfg: PipelineConfig = toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        cfg.validate().map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<()> {
        fn positive(key: &str, v: i64) -> Result<()> {
            if v <= 0 {
                bail!("{key} must be a positive integer (got {v})");
            }
            if v > u32::MAX as i64 {
                bail!("{key} is too large (got {v})");
            }
            Ok(())
        }
        fn positive_f(key: &str, v: f64) -> Result<()> {
            if !(v.is_finite() && v > 0.0) {
                bail!("{key} must be a positive number (got {v})");
            }
            Ok(())
        }
        if self.pipeline.stages.is_empty() {
            bail!("pipeline.stages is empty: name at least one stage");
        }
        positive("pipeline.shards", self.pipeline.shards)?;
        if self.pipeline.threads < 0 {
            bail!("pipeline.threads must be 0 (all cores) or positive (got {})", self.pipeline.threads);
        }
        let c = &self.camera;
        positive("camera.width", c.width)?;
        positive("camera.height", c.height)?;
        if c.width > 8192 || c.height > 8192 {
            bail!("camera.width and camera.height must be at most 8192 (got {}x{})", c.width, c.height);
        }
        if !(c.hfov_deg.is_finite() && c.hfov_deg > 0.0 && c.hfov_deg < 180.0) {
            bail!("camera.hfov_deg must be in (0, 180) degrees (got {})", c.hfov_deg);
        }
        positive("camera.views", c.views)?;
        positive_f("camera.camera_height", c.camera_height)?;
        positive_f("camera.max_depth", c.max_depth)?;
        let s = &self.simulator;
        positive("simulator.scenes", s.scenes)?;
        positive("simulator.episodes_per_scene", s.episodes_per_scene)?;
        if s.max_steps < 2 {
            bail!("simulator.max_steps must be at least 2 (got {})", s.max_steps);
        }
        positive("simulator.rooms_min", s.rooms_min)?;
        if s.rooms_min < 2 {
            bail!("simulator.rooms_min must be at least 2: episodes cross rooms (got {})", s.rooms_min);
        }
        if s.rooms_max < s.rooms_min || s.rooms_max > 8 {
            bail!("simulator.rooms_max must be in [rooms_min, 8] (got {})", s.rooms_max);
        }
        if s.furniture_min < 0 || s.furniture_max < s.furniture_min || s.furniture_max > 8 {
            bail!(
                "simulator.furniture_min/furniture_max must satisfy 0 <= min <= max <= 8 (got {}, {})",
                s.furniture_min,
                s.furniture_max
            );
        }
        positive_f("simulator.agent_radius", s.agent_radius)?;
        positive_f("simulator.nav_cell", s.nav_cell)?;
        positive_f("simulator.goal_radius", s.goal_radius)?;
        positive_f("simulator.candidate_min", s.candidate_min)?;
        if !(s.candidate_max.is_finite() && s.candidate_max > s.candidate_min) {
            bail!("simulator.candidate_max must exceed simulator.candidate_min (got {})", s.candidate_max);
        }
        if s.split.is_empty() {
            bail!("simulator.split must not be empty");
        }
        let w = &self.world;
        positive_f("world.agent_height", w.agent_height)?;
        positive_f("world.agent_radius", w.agent_radius)?;
        positive_f("world.nav_cell", w.nav_cell)?;
        positive_f("world.step_height", w.step_height)?;
        if !(w.max_slope_deg.is_finite() && w.max_slope_deg > 0.0 && w.max_slope_deg < 90.0) {
            bail!("world.max_slope_deg must be in (0, 90) degrees (got {})", w.max_slope_deg);
        }
        if w.kind == WorldKind::Mesh && self.vlnce.splits.is_empty() {
            bail!("vlnce.splits is empty: name at least one split (train, val_seen, val_unseen, ...)");
        }
        let c = &self.capture;
        if c.holdout_every < 0 || c.holdout_every == 1 {
            bail!("capture.holdout_every must be 0 (none) or at least 2 (got {})", c.holdout_every);
        }
        if !(c.depth_scale.is_finite() && c.depth_scale >= 0.0) {
            bail!("capture.depth_scale must be 0 (from the file) or positive metres per unit (got {})", c.depth_scale);
        }
        if !(-1..=65535).contains(&c.invalid_depth) {
            bail!("capture.invalid_depth must be -1 (none) or a 16-bit value (got {})", c.invalid_depth);
        }
        if !(c.intrinsics.is_empty()
            || c.intrinsics.len() == 6 && c.intrinsics.iter().all(|v| v.is_finite() && *v > 0.0))
        {
            bail!("capture.intrinsics must be empty or six positive numbers fx, fy, cx, cy, width, height");
        }
        if self.vlnce.limit < 0 {
            bail!("vlnce.limit must be 0 (all) or positive (got {})", self.vlnce.limit);
        }
        if !(self.project.voxel_size.is_finite() && self.project.voxel_size >= 0.0) {
            bail!(
                "project.voxel_size must be 0 (off) or a positive number of metres (got {})",
                self.project.voxel_size
            );
        }
        let q = &self.stq;
        positive_f("stq.radius", q.radius)?;
        positive_f("stq.voxel", q.voxel)?;
        positive_f("stq.epsilon", q.epsilon)?;
        if q.k == 0 || q.k > 256 {
            bail!("stq.k must be in 1..=256 (got {})", q.k);
        }
        if !(0.0..=1.0).contains(&q.density_quantile) {
            bail!("stq.density_quantile must be in [0, 1] (got {})", q.density_quantile);
        }
        let g = &self.gaussians;
        if g.neighbours == 0 {
            bail!("gaussians.neighbours must be at least 1");
        }
        if !(g.scale_min > 0.0 && g.scale_max >= g.scale_min && g.scale_max.is_finite()) {
            bail!("gaussians.scale_min/scale_max must satisfy 0 < min <= max (got {}, {})", g.scale_min, g.scale_max);
        }
        if !(g.opacity > 0.0 && g.opacity <= 1.0) {
            bail!("gaussians.opacity must be in (0, 1] (got {})", g.opacity);
        }
        let e = &self.encoder;
        let m = &e.model;
        if m.hidden == 0 || m.heads == 0 || m.hidden % m.heads != 0 {
            bail!(
                "encoder.model.hidden must be a positive multiple of encoder.model.heads (got {}, {})",
                m.hidden,
                m.heads
            );
        }
        if m.patch == 0 || m.image % m.patch != 0 || m.layers == 0 || m.intermediate == 0 || m.projection == 0 {
            bail!("encoder.model: image must be a multiple of patch and every size positive");
        }
        if e.batch_views == 0 {
            bail!("encoder.batch_views must be positive");
        }
        crate::encoder::Weights::parse(&e.weights).map_err(|err| anyhow::anyhow!("encoder.weights: {err}"))?;
        let r = &self.render;
        if r.random_targets > 3 {
            bail!("render.random_targets must be at most 3 (got {})", r.random_targets);
        }
        if !(r.alpha_max > 0.0 && r.alpha_max < 1.0) {
            bail!("render.alpha_max must be in (0, 1) (got {})", r.alpha_max);
        }
        if r.feature_map_size == 0 || r.feature_map_size > 8192 {
            bail!("render.feature_map_size must be in 1..=8192 pixels (got {})", r.feature_map_size);
        }
        Ok(())
    }

    pub fn shards(&self) -> u32 {
        self.pipeline.shards as u32
    }

    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::from_hfov(self.camera.width as u32, self.camera.height as u32, self.camera.hfov_deg)
    }

    pub fn rig(&self) -> Rig {
        Rig {
            intrinsics: self.intrinsics(),
            views: self.camera.views as u32,
            camera_height: self.camera.camera_height,
            max_depth: self.camera.max_depth,
        }
    }

    pub fn house_params(&self) -> HouseParams {
        let s = &self.simulator;
        HouseParams {
            rooms_min: s.rooms_min as u32,
            rooms_max: s.rooms_max as u32,
            furniture_min: s.furniture_min as u32,
            furniture_max: s.furniture_max as u32,
            nav_cell: s.nav_cell,
            agent_radius: s.agent_radius,
        }
    }

    pub fn episode_params(&self) -> EpisodeParams {
        EpisodeParams { max_steps: self.simulator.max_steps as u32, ..EpisodeParams::default() }
    }
}
