//! `render` stage (`gaussians`, with the candidates and cameras of `trajectories` →
//! `renders`): at every step, splats the step's Gaussians at each candidate waypoint (and
//! optional random targets, supp. B.2) and renders the world's ground truth there. With
//! `render.feature_maps` it reads `feature_cloud` too and splats, at every rendered view, the
//! step's feature Gaussians (the Gaussians carrying descriptors read off M_t, as `fuse` builds
//! them) into a feature map of `render.feature_map_size`² pixels.
//!
//! Cost of the feature maps: 4·D·side² bytes per view (D the feature cloud's width: 768 ×
//! 14² × 4 = 602 kB per view for ViT-B/16's hidden tokens at the default side, against 602 kB
//! for the 224² rgb), linear in the number of views; per step the descriptors are computed
//! once from M_t (one nearest-neighbour query per Gaussian, as `fuse` does), and a batch of
//! targets holds its views' maps until it is written.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array, UInt8Array};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::arrays::{fixed_size_list, list, spec_type};
use crate::dataset::feature_cloud::StepClouds;
use crate::dataset::gaussians::decode_gaussians;
use crate::dataset::intervals::for_each_step;
use crate::dataset::trajectories::{read_step_context, StepContext};
use crate::dataset::{self, PartWriter};
use crate::gaussians::learned::LearnedInitialiser;
use crate::geometry::{floor_distance, Intrinsics, Pose};
use crate::pipeline::{seeded_rng, PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::render::splat::gpu::GpuOptions;
use crate::render::splat::{DeviceChoice, Gaussians, SplatCamera, SplatImage, SplatSettings, Splatter};
use crate::render::volume::CloudIndex;
use crate::world::{CaptureWorld, World, Worlds};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetViews {
    /// The whole panorama at the target, with the agent's heading.
    Panorama,
    /// One view at the target, looking along the direction from the agent to it. Candidates
    /// lie where straight walking ends, so this view mostly faces the wall just behind the
    /// candidate: easy to render, and not what the policy sees.
    Facing,
    /// One view at the target at a random heading (supp. B.2), seeded by the step, the
    /// candidate and `render.seed`: the cost of `facing` without its bias.
    RandomHeading,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RenderConfig {
    pub views: TargetViews,
    /// Extra targets per step: random candidates away from visited positions, at a random
    /// heading (the pre-training protocol of supp. B.2). At most 3.
    pub random_targets: u32,
    pub seed: u64,
    /// gsplat's alpha clamp (0.999; 0.99 reproduces the Inria code).
    pub alpha_max: f32,
    /// Record wall time per view in `render_ms` (makes outputs differ between runs).
    pub timing: bool,
    /// auto (a hardware GPU when there is one, else the CPU), cpu or gpu (any wgpu
    /// adapter, software included). GPU and CPU agree to 1e-5, not bit for bit.
    pub device: DeviceChoice,
    /// Also splat a feature map at every rendered view, from the step's feature Gaussians:
    /// its Gaussians carrying descriptors read off M_t as `fuse` reads them (the
    /// `fuse.descriptor_neighbours` nearest points within `fuse.volume.query_radius`). Needs
    /// the `encode` stage (`feature_cloud`) before `render`. Stored in `feature_map`, side ×
    /// side × D channel-last; 4·D·side² bytes per view (768 × 14² × 4 = 602 kB at ViT-B/16).
    pub feature_maps: bool,
    /// Side in pixels of the stored feature maps, splatted at that size directly (the view's
    /// camera with its intrinsics scaled to side × side). 14: CLIP ViT-B/16's patch grid at
    /// 224. At least 1.
    pub feature_map_size: u32,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig {
            views: TargetViews::Panorama,
            random_targets: 0,
            seed: 0,
            alpha_max: 0.999,
            timing: false,
            device: DeviceChoice::Auto,
            feature_maps: false,
            feature_map_size: 14,
        }
    }
}

impl RenderConfig {
    /// The optional `renders` columns this configuration writes.
    fn optional_columns(&self) -> &'static [&'static str] {
        if self.feature_maps {
            &["render.feature_maps"]
        } else {
            &[]
        }
    }
}

/// The inputs of `render`: `feature_cloud` joins them with `render.feature_maps`.
const INPUTS: &[&str] = &["gaussians", "trajectories"];
const INPUTS_WITH_FEATURES: &[&str] = &["gaussians", "trajectories", "feature_cloud"];

/// Checks what `render.feature_maps` needs of the pipeline: the `encode` stage before
/// `render` (the feature cloud) and the descriptor settings it shares with `fuse`.
pub fn check_feature_maps(cfg: &PipelineConfig) -> Result<()> {
    if !cfg.render.feature_maps {
        return Ok(());
    }
    let stages = &cfg.pipeline.stages;
    let at = |n: StageName| stages.iter().position(|&s| s == n);
    match (at(StageName::Encode), at(StageName::Render)) {
        (None, _) => bail!(
            "render.feature_maps = true splats descriptors read off the feature cloud, but pipeline.stages has no \
             \"encode\" stage (it writes feature_cloud): add \"encode\" before \"render\", or set \
             render.feature_maps = false"
        ),
        (Some(e), Some(r)) if e > r => bail!(
            "render.feature_maps = true reads feature_cloud, but pipeline.stages lists \"encode\" after \"render\": \
             list it before"
        ),
        _ => {}
    }
    cfg.fuse.descriptor_settings().check().context("render.feature_maps")
}

pub struct RenderStage;

/// One viewpoint to render.
#[derive(Debug, Clone)]
pub struct Target {
    pub kind: &'static str,
    pub candidate: u32,
    /// (view index, pose) of each view.
    pub views: Vec<(u32, Pose)>,
    pub nearest_visited: f64,
    /// A held-out frame of a capture: its own camera and its recording as ground truth
    /// (other targets use the step's camera and the world's render).
    pub recorded: Option<(Intrinsics, crate::sim::View)>,
}

/// ETPNav's `loc_noise`: a candidate this close (floor distance, metres) to a position the
/// agent stood on is a visited node.
pub const VISITED_RADIUS: f64 = 0.5;

/// Floor distance from `p` to the nearest of the agent's positions so far.
pub fn nearest_visited(p: [f64; 3], visited: &[[f64; 3]]) -> f64 {
    visited.iter().map(|&v| floor_distance(p, v)).fold(f64::INFINITY, f64::min)
}

/// The targets of one step.
pub fn targets(cfg: &PipelineConfig, ctx: &StepContext, visited: &[[f64; 3]]) -> Vec<Target> {
    let rig = cfg.rig();
    let r = &cfg.render;
    let nearest = |p: [f64; 3]| nearest_visited(p, visited);
    let mut out = Vec::new();
    for (k, c) in ctx.candidates.iter().enumerate() {
        let views = match r.views {
            TargetViews::Panorama => (0..rig.views).map(|v| (v, rig.pose(c.position, ctx.agent_heading, v))).collect(),
            TargetViews::Facing => vec![(0, rig.pose(c.position, ctx.agent_heading - c.angle, 0))],
            TargetViews::RandomHeading => {
                let mut rng = seeded_rng(&format!("heading/{}/{}/{}/{k}", r.seed, ctx.episode_id, ctx.step));
                vec![(0, rig.pose(c.position, rng.random_range(0.0..std::f64::consts::TAU), 0))]
            }
        };
        out.push(Target {
            kind: "candidate",
            candidate: k as u32,
            views,
            nearest_visited: nearest(c.position),
            recorded: None,
        });
    }
    if r.random_targets > 0 {
        // Seeded by the step's identity so shards and reruns agree.
        let mut rng = seeded_rng(&format!("{}/{}/{}", r.seed, ctx.episode_id, ctx.step));
        let unvisited: Vec<usize> =
            (0..ctx.candidates.len()).filter(|&k| nearest(ctx.candidates[k].position) > VISITED_RADIUS).collect();
        for _ in 0..r.random_targets.min(3) {
            if unvisited.is_empty() {
                break;
            }
            let k = unvisited[rng.random_range(0..unvisited.len())];
            let c = &ctx.candidates[k];
            let heading = rng.random_range(0.0..std::f64::consts::TAU);
            let views = match r.views {
                TargetViews::Panorama => (0..rig.views).map(|v| (v, rig.pose(c.position, heading, v))).collect(),
                TargetViews::Facing | TargetViews::RandomHeading => vec![(0, rig.pose(c.position, heading, 0))],
            };
            out.push(Target {
                kind: "random",
                candidate: k as u32,
                views,
                nearest_visited: nearest(c.position),
                recorded: None,
            });
        }
    }
    out
}

/// Held-out frames decoded and splatted together (each holds its photo, depth and
/// splatted image while its batch is written).
const HOLDOUT_BATCH: usize = 8;

/// Held-out frames of a capture as targets (kind `holdout`, `candidate` = frame index).
fn holdout_targets(c: &CaptureWorld, frames: &[usize], visited: &[[f64; 3]]) -> Result<Vec<Target>> {
    frames
        .iter()
        .map(|&k| {
            let frame = c.index.load_frame(k)?;
            let t = frame.pose.translation;
            let nearest = nearest_visited([t.x, t.y, t.z], visited);
            Ok(Target {
                kind: "holdout",
                candidate: k as u32,
                views: vec![(0, frame.pose)],
                nearest_visited: nearest,
                recorded: Some((frame.intrinsics, crate::sim::View { rgb: frame.rgb, depth: frame.depth })),
            })
        })
        .collect()
}

/// The Gaussians of one step of a `gaussians` part, as the render stages splat them: the
/// stored (analytic) ones, or with learned Gaussians the network's rotation, scale and
/// opacity on the step's whole P′_t (means and colours stay the primitives').
pub fn step_gaussians(
    batch: &RecordBatch,
    g_path: &std::path::Path,
    learned: Option<&LearnedInitialiser>,
    id: &str,
    step: u32,
) -> Result<Gaussians> {
    let mut g = decode_gaussians(batch, g_path)?;
    if let Some(model) = learned {
        // Colours are stored as u8 / 255, so this is exact.
        let colours: Vec<[u8; 3]> =
            g.features.chunks_exact(3).map(|c| [0, 1, 2].map(|k| (c[k] * 255.0).round() as u8)).collect();
        let p = model
            .try_initialise(&g.means, &colours)
            .map_err(|e| anyhow!("{}: episode {id} step {step}: learned Gaussians: {e:#}", g_path.display()))?;
        (g.quats, g.scales, g.opacities) = (p.quats, p.scales, p.opacities);
    }
    Ok(g)
}

/// The `trajectories` context of a step that has Gaussians; its absence is an error naming
/// both parts.
pub fn step_context<'a>(
    contexts: &'a BTreeMap<(String, u32), StepContext>,
    id: &str,
    step: u32,
    g_path: &std::path::Path,
    traj_path: &std::path::Path,
) -> Result<&'a StepContext> {
    contexts.get(&(id.to_string(), step)).ok_or_else(|| {
        anyhow!("{}: episode {id} step {step} has Gaussians but no step in {}", g_path.display(), traj_path.display())
    })
}

/// What one step's targets are rendered with.
struct TargetBatch<'a> {
    cfg: &'a PipelineConfig,
    splatter: &'a Splatter,
    settings: &'a SplatSettings,
    gaussians: &'a Gaussians,
    world: &'a World,
    step: &'a StepContext,
    /// With `render.feature_maps`: the step's feature Gaussians and the maps' side.
    features: Option<(&'a Gaussians, u32)>,
}

impl TargetBatch<'_> {
    /// Splats `targets` (numbered from `first` in the `target` column) in one batch (one GPU
    /// submission), pairs each view with its ground truth (the world's render, or a
    /// recorded frame) and writes their rows. Returns the number of views.
    fn render(&self, targets: Vec<Target>, first: u32, writer: &mut PartWriter) -> Result<u64> {
        let (cfg, sc, g) = (self.cfg, self.step, self.gaussians);
        let intr = sc.views[0].2;
        let cams: Vec<SplatCamera> = targets
            .iter()
            .flat_map(|t| {
                let cam_intr = t.recorded.as_ref().map_or(intr, |r| r.0);
                t.views.iter().map(move |(_, p)| SplatCamera::from_pose(p, &cam_intr))
            })
            .collect();
        if cams.is_empty() {
            return Ok(0);
        }
        let started = Instant::now();
        let mut images = self.splatter.render_views(g, &cams, self.settings)?.into_iter();
        let ms = started.elapsed().as_secs_f64() * 1e3 / cams.len() as f64;
        // Feature maps: the same views, their intrinsics scaled to side × side (after the
        // timing: render_ms stays the image's time).
        let mut maps = match self.features {
            Some((fg, side)) => {
                let small: Vec<SplatCamera> = cams.iter().map(|c| c.resized(side)).collect();
                Some(self.splatter.render_views(fg, &small, self.settings)?.into_iter())
            }
            None => None,
        };
        let mut rows = RowBuilder::default();
        for (t, mut target) in targets.into_iter().enumerate() {
            // A recorded target has one view: its recording moves into the row.
            let mut recorded = target.recorded.take();
            for (view, pose) in &target.views {
                let img = images.next().expect("one image per camera");
                let map = maps.as_mut().map(|m| m.next().expect("one feature map per camera"));
                let (view_intr, gt) = match recorded.take() {
                    Some((i, v)) => (i, v),
                    None => (intr, self.world.render_view(pose, &intr, cfg.camera.max_depth)?),
                };
                rows.push(
                    sc,
                    first + t as u32,
                    &target,
                    *view,
                    pose,
                    &view_intr,
                    &img,
                    gt,
                    g.len() as u32,
                    cfg.render.timing.then_some(ms as f32),
                    map.as_ref(),
                );
            }
        }
        let views = cams.len() as u64;
        writer.write(&rows.finish(writer.schema())?)?;
        Ok(views)
    }
}

impl Stage for RenderStage {
    fn name(&self) -> StageName {
        StageName::Render
    }
    fn inputs(&self, cfg: &PipelineConfig) -> &'static [&'static str] {
        if cfg.render.feature_maps {
            INPUTS_WITH_FEATURES
        } else {
            INPUTS
        }
    }
    fn output(&self) -> &'static str {
        "renders"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        check_feature_maps(cfg)?;
        // `gpu` must find an adapter now, not after the CPU stages before it; `auto` falls
        // back to the CPU by design.
        if cfg.render.device == DeviceChoice::Gpu {
            Splatter::select(DeviceChoice::Gpu, &GpuOptions::default())?;
        }
        // Learned Gaussians: the weights must load now, not after the stages before this one.
        if let Some(w) = cfg.gaussians.learned_weights()? {
            LearnedInitialiser::load(&w, None)?;
        }
        crate::world::preflight(cfg)
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        // Ground truth comes from the world: its scenes and camera are inputs too.
        let mut c =
            serde_json::json!({ "render": cfg.render, "camera": cfg.camera, "world": crate::world::world_config(cfg) });
        // The feature-map settings join the configuration only when on, so a run without
        // them keeps the configuration (and the cache key) it had before they existed.
        if let Some(r) = c["render"].as_object_mut() {
            r.remove("feature_maps");
            r.remove("feature_map_size");
        }
        if cfg.render.feature_maps {
            c["feature_maps"] = serde_json::json!({
                "size": cfg.render.feature_map_size,
                "width": cfg.encoder.feature_size(),
                "descriptors": cfg.fuse.descriptor_settings(),
            });
        }
        // Learned Gaussians are regressed here: the weights (path and sha256, or the seed)
        // are this dataset's input. Analytic runs keep the configuration they had.
        if let Ok(Some(w)) = cfg.gaussians.learned_weights() {
            c["learned_gaussians"] = w.describe().unwrap_or_else(|e| serde_json::json!({ "error": format!("{e:#}") }));
        }
        c
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let (g_path, traj_path) = (ctx.input(0), ctx.input(1));
        let contexts: BTreeMap<(String, u32), StepContext> =
            read_step_context(traj_path)?.into_iter().map(|s| ((s.episode_id.clone(), s.step), s)).collect();
        let settings = SplatSettings { alpha_max: cfg.render.alpha_max, ..SplatSettings::default() };
        let splatter = Splatter::select(cfg.render.device, &GpuOptions::default())?;
        let spec = dataset::spec("renders")?;
        let side = cfg.render.feature_map_size;
        let width = cfg.encoder.feature_size();
        let map_len = i32::try_from(width as u64 * side as u64 * side as u64).ok().filter(|&n| n > 0);
        let map_len = match (cfg.render.feature_maps, map_len) {
            (false, _) => 0,
            (true, Some(n)) => n,
            (true, None) => bail!(
                "render.feature_map_size {side}: a {side} x {side} x {width} feature map does not fit one row \
                 (at most 2^31 values)"
            ),
        };
        let mut writer =
            PartWriter::create_with(&ctx.output, spec, &[("feature_map", map_len)], cfg.render.optional_columns(), 64)?;
        let mut features =
            if cfg.render.feature_maps { Some(StepFeatures::open(ctx.input(2), width, cfg)?) } else { None };
        let mut worlds = Worlds::new(cfg);
        let mut progress =
            Progress::new(format!("render {}/{}", ctx.shard, ctx.shards), contexts.len() as u64, "steps");
        let mut views_done = 0u64;
        let learned = match cfg.gaussians.learned_weights()? {
            Some(w) => Some(LearnedInitialiser::load(&w, None)?),
            None => None,
        };
        for_each_step(g_path, "gaussians", |id, step, batch| {
            let g = step_gaussians(batch, g_path, learned.as_ref(), id, step)?;
            let sc = step_context(&contexts, id, step, g_path, traj_path)?;
            let world = worlds
                .get(&sc.scene_id)
                .map_err(|e| anyhow!("{}: episode {id}: ground truth: {e:#}", traj_path.display()))?;
            let visited: Vec<[f64; 3]> =
                contexts.range((id.to_string(), 0)..=(id.to_string(), step)).map(|(_, s)| s.agent_position).collect();
            let fg = match features.as_mut() {
                Some(f) => Some(f.step(&g, id, step)?),
                None => None,
            };
            let batch = TargetBatch {
                cfg,
                splatter: &splatter,
                settings: &settings,
                gaussians: &g,
                world,
                step: sc,
                features: fg.as_ref().map(|fg| (fg, side)),
            };
            let targets = targets(cfg, sc, &visited);
            let mut first = targets.len() as u32;
            views_done += batch.render(targets, 0, &mut writer)?;
            if let World::Capture(c) = world {
                // Held-out frames are rendered once, from everything the capture observed,
                // a few at a time: a long capture holds hundreds.
                let last =
                    contexts.range((id.to_string(), 0)..=(id.to_string(), u32::MAX)).next_back().map(|(k, _)| k.1);
                if last == Some(step) {
                    for frames in c.held_out_frames().chunks(HOLDOUT_BATCH) {
                        views_done += batch.render(holdout_targets(c, frames, &visited)?, first, &mut writer)?;
                        first += frames.len() as u32;
                    }
                }
            }
            progress.inc(1);
            Ok(())
        })?;
        progress.finish();
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats: [("views".to_string(), views_done)].into(), device: Some(splatter.describe()) })
    }
}

/// The feature Gaussians of each step, from a `feature_cloud` part read alongside the
/// `gaussians` part (M_t grown step by step, as `fuse` reads it).
struct StepFeatures {
    clouds: StepClouds,
    path: std::path::PathBuf,
    width: usize,
    descriptors: super::fuse::DescriptorSettings,
}

impl StepFeatures {
    fn open(path: &std::path::Path, width: usize, cfg: &PipelineConfig) -> Result<StepFeatures> {
        Ok(StepFeatures {
            clouds: StepClouds::open(path)?,
            path: path.to_path_buf(),
            width,
            descriptors: cfg.fuse.descriptor_settings(),
        })
    }

    /// The feature Gaussians of step `step` of episode `id`: `g` carrying descriptors of M_t.
    fn step(&mut self, g: &Gaussians, id: &str, step: u32) -> Result<Gaussians> {
        let m = self.clouds.at(id, step)?;
        if m.is_empty() {
            bail!(
                "{}: no feature-cloud rows of episode {id} at or before step {step} (render.feature_maps needs M_t)",
                self.path.display()
            );
        }
        if m.width != self.width {
            bail!(
                "{}: the feature cloud holds {}-wide features but the encoder settings give {} \
                 (encoder.patch_features with the encoder's model): rerun encode",
                self.path.display(),
                m.width,
                self.width
            );
        }
        Ok(self.descriptors.feature_gaussians(g, &CloudIndex::new(m)))
    }
}

/// Column buffers of the renders being written.
#[derive(Default)]
struct RowBuilder {
    ids: Vec<String>,
    scenes: Vec<String>,
    splits: Vec<String>,
    steps: Vec<u32>,
    targets: Vec<u32>,
    kinds: Vec<&'static str>,
    candidates: Vec<u32>,
    views: Vec<u32>,
    c2w: Vec<f32>,
    intr: Vec<Intrinsics>,
    rgb: Vec<f32>,
    alpha: Vec<f32>,
    depth: Vec<f32>,
    gt_rgb: Vec<u8>,
    gt_depth: Vec<f32>,
    pixels: Vec<usize>,
    n_gaussians: Vec<u32>,
    render_ms: Vec<Option<f32>>,
    nearest: Vec<f32>,
    /// Feature maps, row after row (render.feature_maps; empty otherwise), and their shape.
    feature_maps: Vec<f32>,
    feature_shape: Option<(u32, u32)>,
}

impl RowBuilder {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        sc: &StepContext,
        target: u32,
        t: &Target,
        view: u32,
        pose: &Pose,
        intr: &Intrinsics,
        img: &SplatImage,
        gt: crate::sim::View,
        n: u32,
        ms: Option<f32>,
        map: Option<&SplatImage>,
    ) {
        self.ids.push(sc.episode_id.clone());
        self.scenes.push(sc.scene_id.clone());
        self.splits.push(sc.split.clone());
        self.steps.push(sc.step);
        self.targets.push(target);
        self.kinds.push(t.kind);
        self.candidates.push(t.candidate);
        self.views.push(view);
        self.c2w.extend(pose.to_row_major());
        self.intr.push(*intr);
        self.rgb.extend(&img.colour);
        self.alpha.extend(&img.alpha);
        self.depth.extend(&img.depth);
        self.gt_rgb.extend(gt.rgb);
        self.gt_depth.extend(gt.depth);
        self.pixels.push((intr.width * intr.height) as usize);
        self.n_gaussians.push(n);
        self.render_ms.push(ms);
        self.nearest.push(t.nearest_visited as f32);
        if let Some(m) = map {
            // The splat's own layout: row-major H × W × D.
            self.feature_maps.extend(&m.colour);
            self.feature_shape = Some((m.width, m.channels as u32));
        }
    }

    fn finish(self, schema: arrow::datatypes::SchemaRef) -> Result<RecordBatch> {
        let spec = dataset::spec("renders")?;
        let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
        let u = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
        let s = |v: &[String]| -> ArrayRef { Arc::new(StringArray::from_iter_values(v.iter())) };
        let px3: Vec<usize> = self.pixels.iter().map(|p| 3 * p).collect();
        let columns: Vec<ArrayRef> = vec![
            s(&self.ids),
            s(&self.scenes),
            s(&self.splits),
            u(self.steps),
            u(self.targets),
            Arc::new(StringArray::from(self.kinds)),
            u(self.candidates),
            u(self.views),
            fixed_size_list(spec_type(spec, "c2w"), f(self.c2w))?,
            f(self.intr.iter().map(|i| i.fx as f32).collect()),
            f(self.intr.iter().map(|i| i.fy as f32).collect()),
            f(self.intr.iter().map(|i| i.cx as f32).collect()),
            f(self.intr.iter().map(|i| i.cy as f32).collect()),
            u(self.intr.iter().map(|i| i.width).collect()),
            u(self.intr.iter().map(|i| i.height).collect()),
            list(spec_type(spec, "rgb"), &px3, f(self.rgb))?,
            list(spec_type(spec, "alpha"), &self.pixels, f(self.alpha))?,
            list(spec_type(spec, "depth"), &self.pixels, f(self.depth))?,
            list(spec_type(spec, "gt_rgb"), &px3, Arc::new(UInt8Array::from(self.gt_rgb)))?,
            list(spec_type(spec, "gt_depth"), &self.pixels, f(self.gt_depth))?,
            u(self.n_gaussians),
            Arc::new(Float32Array::from(self.render_ms)),
            f(self.nearest),
        ];
        let mut columns = columns;
        // The optional columns are in the writer's schema when render.feature_maps is on.
        if let Ok(field) = schema.field_with_name("feature_map") {
            let n = self.ids.len();
            let (side, width) = self.feature_shape.unwrap_or_default();
            columns.push(fixed_size_list(field.data_type(), f(self.feature_maps))?);
            columns.push(u(vec![side; n]));
            columns.push(u(vec![width; n]));
        }
        Ok(RecordBatch::try_new(schema, columns)?)
    }
}
