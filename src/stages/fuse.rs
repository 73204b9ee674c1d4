//! `fuse` stage (`gaussians`, with the context of `trajectories`, `feature_cloud` and
//! `episodes` → `future_nodes`): at every candidate waypoint of every step, renders a
//! 12-view future panorama both ways — the image I_g and the feature map F_g by splatting,
//! and the NeRF feature map by volume rendering the feature cloud M_t (paper Eq. 7–11) —
//! unites them per view, averages the views and projects the mean to one future node
//! (Eq. 12–14). Beside it each row carries ETPNav's ghost-node feature (the CLIP embedding
//! of the current view facing the candidate), the visited flag and the teacher's signals.
//!
//! Feature Gaussians are the step's Gaussians (analytic or learned: same means, rotations,
//! scales and opacities) carrying a descriptor read off M_t: the inverse-distance-weighted
//! mean feature of the `descriptor_neighbours` nearest points of M_t within the volume
//! branch's query radius R (zero where none is that close). Their D channels are CLIP's, so
//! F_g and the NeRF branch see the same features.
//!
//! Nothing here is written per view: the panoramas live only while their step is fused.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt32Array};
use candle_core::{DType, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::arrays::{fixed_size_list, list, spec_type};
use crate::dataset::episodes::read_episodes;
use crate::dataset::feature_cloud::StepClouds;
use crate::dataset::intervals::for_each_step;
use crate::dataset::trajectories::{decode_views, read_step_context, StepContext};
use crate::dataset::{self, open_part, PartWriter};
use crate::encoder::clip::{l2_normalise, ClipVision};
use crate::encoder::preprocess::clip_preprocess;
use crate::encoder::Weights;
use crate::fusion::{Branches, FusionConfig, FusionInputs, FusionNet};
use crate::gaussians::learned::LearnedInitialiser;
use crate::geometry::{Intrinsics, Pose};
use crate::pipeline::{seeded_rng, PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::render::splat::gpu::GpuOptions;
use crate::render::splat::{Gaussians, SplatCamera, SplatSettings, Splatter};
use crate::render::volume::{CloudIndex, VolumeRenderer, VolumeSettings};
use crate::sim::Rig;
use crate::world::Worlds;

/// The heading of view 0 of a future panorama.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FutureHeadings {
    /// The agent's heading, as its current panorama (what a policy sees on arriving there
    /// without turning).
    Agent,
    /// A random heading per candidate, seeded by `fuse.seed`, the episode, the step and the
    /// candidate (the pre-training protocol of supp. B.2: the views are not aligned with the
    /// walk).
    Random,
}

/// `[fuse]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FuseConfig {
    /// Which branches make the view representation: `united` (3DGS + NeRF, the paper),
    /// `image` (the 3DGS branch only) or `feature` (the NeRF branch only). A branch that is
    /// off is not rendered.
    pub branches: Branches,
    /// Weights of the fusion networks (φg2, the cross-attention, the projections): a
    /// safetensors file with the names of [`FusionNet::tensor_shapes`], or `random:SEED`
    /// (smoke runs only: meaningless future nodes; recorded in the manifest).
    pub weights: String,
    pub headings: FutureHeadings,
    pub seed: u64,
    /// Views of a future panorama, evenly spaced clockwise (the paper's 12).
    pub views: u32,
    /// Also write the per-view representations (`view_embeddings`, views × width per row).
    pub keep_views: bool,
    /// Side of the splatted image I_g in pixels; CLIP's preprocessing resizes it to the
    /// encoder's input as it resizes any image. 0: the encoder's input size (224), no resize.
    /// Splatting 12 views per candidate is most of the 3DGS branch's time: 112 is 4× cheaper.
    pub image_size: u32,
    /// Nearest points of M_t averaged into a feature Gaussian's descriptor.
    pub descriptor_neighbours: usize,
    /// Candidates fused together (memory: each holds `views` images, feature maps and ray grids).
    pub batch_candidates: usize,
    pub fusion: FusionConfig,
    pub volume: VolumeSettings,
}

impl Default for FuseConfig {
    fn default() -> Self {
        FuseConfig {
            branches: Branches::United,
            weights: "random:0".into(),
            headings: FutureHeadings::Agent,
            seed: 0,
            views: 12,
            keep_views: false,
            image_size: 0,
            descriptor_neighbours: 3,
            batch_candidates: 4,
            fusion: FusionConfig::default(),
            volume: VolumeSettings::default(),
        }
    }
}

impl FuseConfig {
    /// Settings checked against each other and against the encoder whose features M holds.
    pub fn check(&self, cfg: &PipelineConfig) -> Result<()> {
        if self.views == 0 {
            bail!("fuse.views must be at least 1");
        }
        self.descriptor_settings().check()?;
        if self.image_size == 1 {
            bail!("fuse.image_size must be 0 (the encoder's input size) or at least 2 pixels");
        }
        if self.batch_candidates == 0 {
            bail!("fuse.batch_candidates must be at least 1");
        }
        self.fusion.check()?;
        self.volume.check()?;
        let width = cfg.encoder.feature_size();
        if self.volume.network.feature != width {
            bail!(
                "fuse.volume.network.feature is {} but the feature cloud holds {width}-wide features \
                 (encoder.patch_features with the encoder's model): set it to {width}",
                self.volume.network.feature
            );
        }
        Weights::parse(&self.weights).context("fuse.weights")?;
        Ok(())
    }

    /// The sizes the other networks fix for the fusion networks.
    fn inputs(&self, cfg: &PipelineConfig) -> FusionInputs {
        FusionInputs {
            image_hidden: cfg.encoder.model.hidden,
            feature_channels: cfg.encoder.feature_size(),
            nerf_embedding: self.volume.network.embedding,
        }
    }

    fn load_fusion(&self, cfg: &PipelineConfig) -> Result<FusionNet> {
        let inputs = self.inputs(cfg);
        match Weights::parse(&self.weights)? {
            Weights::Random(seed) => FusionNet::random(&self.fusion, inputs, seed, DType::F32),
            Weights::File(p) => FusionNet::load(&p, &self.fusion, inputs, DType::F32)
                .with_context(|| format!("fuse.weights: {}", p.display())),
        }
    }

    /// How feature Gaussians read their descriptors off M_t: the one definition `fuse`'s F_g
    /// and `render`'s feature maps share.
    pub fn descriptor_settings(&self) -> DescriptorSettings {
        DescriptorSettings { neighbours: self.descriptor_neighbours, radius: self.volume.query_radius }
    }

    fn uses_splat(&self) -> bool {
        self.branches != Branches::Feature
    }

    fn uses_volume(&self) -> bool {
        self.branches != Branches::Image
    }
}

pub struct FuseStage;

impl Stage for FuseStage {
    fn name(&self) -> StageName {
        StageName::Fuse
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["gaussians", "trajectories", "feature_cloud", "episodes"]
    }
    fn output(&self) -> &'static str {
        "future_nodes"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        cfg.fuse.check(cfg)?;
        cfg.encoder.preflight()?;
        cfg.fuse.load_fusion(cfg)?;
        if cfg.fuse.uses_volume() {
            VolumeRenderer::new(&cfg.fuse.volume).context("fuse.volume.weights")?;
        }
        if let Some(w) = cfg.gaussians.learned_weights()? {
            LearnedInitialiser::load(&w, None)?;
        }
        crate::world::preflight(cfg)
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        let describe = |w: &str| {
            Weights::parse(w)
                .and_then(|w| w.describe())
                .unwrap_or_else(|e| serde_json::json!({ "error": format!("{e:#}") }))
        };
        let mut c = serde_json::json!({
            "fuse": cfg.fuse,
            "fusion_weights": describe(&cfg.fuse.weights),
            "volume_weights": describe(&cfg.fuse.volume.weights),
            "encoder": cfg.encoder.manifest_config(),
            "camera": cfg.camera,
            "alpha_max": cfg.render.alpha_max,
            // Candidate positions and goals are walked on the world's nav map.
            "world": crate::world::world_config(cfg),
        });
        if let Ok(Some(w)) = cfg.gaussians.learned_weights() {
            c["learned_gaussians"] = w.describe().unwrap_or_else(|e| serde_json::json!({ "error": format!("{e:#}") }));
        }
        c
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let f = &cfg.fuse;
        f.check(cfg)?;
        let (g_path, traj_path, cloud_path, ep_path) = (ctx.input(0), ctx.input(1), ctx.input(2), ctx.input(3));
        let contexts: BTreeMap<(String, u32), StepContext> =
            read_step_context(traj_path)?.into_iter().map(|s| ((s.episode_id.clone(), s.step), s)).collect();
        let goals: BTreeMap<String, [f64; 3]> =
            read_episodes(ep_path)?.into_iter().map(|e| (e.episode_id, e.goal_position)).collect();
        let enc = cfg.encoder.load("fuse")?;
        let ghost = ghost_features(&enc, cfg, traj_path, &contexts)?;
        let net = f.load_fusion(cfg)?;
        let volume = if f.uses_volume() { Some(VolumeRenderer::new(&f.volume)?) } else { None };
        let splatter = Splatter::select(cfg.render.device, &GpuOptions::default())?;
        let learned = match cfg.gaussians.learned_weights()? {
            Some(w) => Some(LearnedInitialiser::load(&w, None)?),
            None => None,
        };
        let spec = dataset::spec("future_nodes")?;
        let width = f.fusion.output as i32;
        let sizes = [("future", width), ("candidate_feature", enc.config.projection as i32)];
        let mut writer = PartWriter::create_sized(&ctx.output, spec, &sizes, 256)?;
        let mut clouds = StepClouds::open(cloud_path)?;
        let mut worlds = Worlds::new(cfg);
        let mut progress = Progress::new(format!("fuse {}/{}", ctx.shard, ctx.shards), contexts.len() as u64, "steps");
        let fuser = Fuser {
            cfg,
            enc: &enc,
            net: &net,
            volume: volume.as_ref(),
            splatter: &splatter,
            settings: SplatSettings { alpha_max: cfg.render.alpha_max, ..SplatSettings::default() },
        };
        let (mut rows_done, mut views_done) = (0u64, 0u64);
        for_each_step(g_path, "gaussians", |id, step, batch| {
            let started = std::time::Instant::now();
            let g = super::render::step_gaussians(batch, g_path, learned.as_ref(), id, step)?;
            let sc = super::render::step_context(&contexts, id, step, g_path, traj_path)?;
            let m = clouds.at(id, step)?;
            if m.is_empty() && f.branches != Branches::Image {
                bail!("{}: no feature-cloud rows of episode {id} at or before step {step}", cloud_path.display());
            }
            let goal = goals.get(id).ok_or_else(|| {
                anyhow!("{}: episode {id} has steps but no row in {}", traj_path.display(), ep_path.display())
            })?;
            let world = worlds
                .get(&sc.scene_id)
                .map_err(|e| anyhow!("{}: episode {id}: nav map: {e:#}", traj_path.display()))?;
            let visited: Vec<[f64; 3]> =
                contexts.range((id.to_string(), 0)..=(id.to_string(), step)).map(|(_, s)| s.agent_position).collect();
            let mut rows = Rows::default();
            let teacher = Teacher::new(world, sc, *goal)?;
            let headings = future_headings(f, sc);
            // M_t's KD-tree and the feature Gaussians, once for all the step's candidates.
            let index = CloudIndex::new(m);
            let fg = if f.uses_splat() {
                f.descriptor_settings().feature_gaussians(&g, &index)
            } else {
                Gaussians::default()
            };
            for first in (0..sc.candidates.len()).step_by(f.batch_candidates) {
                let ks: Vec<usize> = (first..(first + f.batch_candidates).min(sc.candidates.len())).collect();
                let fused = fuser
                    .fuse(&g, &fg, &index, sc, &ks, &headings)
                    .map_err(|e| anyhow!("{}: episode {id} step {step}: {e:#}", g_path.display()))?;
                views_done += (ks.len() * f.views as usize) as u64;
                for (j, &k) in ks.iter().enumerate() {
                    let c = &sc.candidates[k];
                    let nearest = super::render::nearest_visited(c.position, &visited);
                    let ghost =
                        ghost.get(&(id.to_string(), step, nearest_view(c.angle, sc.views.len()))).ok_or_else(|| {
                            anyhow!(
                                "{}: episode {id} step {step}: no current view faces candidate {k}",
                                traj_path.display()
                            )
                        })?;
                    rows.push(Row {
                        sc,
                        candidate: k as u32,
                        heading: headings[k],
                        future: &fused.futures[j],
                        ghost,
                        views: f.keep_views.then(|| fused.views[j].as_slice()),
                        visited: nearest <= super::render::VISITED_RADIUS,
                        goal_distance: teacher.distances[k],
                        teacher: teacher.pick == Some(k),
                    });
                }
            }
            // For growth measurements (RUST_LOG=unitedvln::stages::fuse=debug).
            tracing::debug!(
                "fuse: episode {id} step {step}: {} candidates, {} Gaussians, {} points of M_t, {:.2} s",
                rows.len(),
                g.len(),
                m.len(),
                started.elapsed().as_secs_f64()
            );
            rows_done += rows.len() as u64;
            if !rows.is_empty() {
                writer.write(&rows.finish(writer.schema())?)?;
            }
            progress.inc(1);
            Ok(())
        })?;
        progress.finish();
        let info = writer.finish()?;
        let stats = [("candidates".to_string(), rows_done), ("future_views".to_string(), views_done)].into();
        // The splatter's device, and where CLIP ran under "encoder".
        let mut device = splatter.describe();
        device["encoder"] = enc.describe_device();
        Ok(ShardOutput { info, stats, device: Some(device) })
    }
}

/// The current view facing a candidate: views are 2π/views apart clockwise from the
/// heading, the sense of candidate angles.
pub fn nearest_view(angle: f64, views: usize) -> u32 {
    let step = std::f64::consts::TAU / views as f64;
    ((angle.rem_euclid(std::f64::consts::TAU) / step).round() as usize % views) as u32
}

/// World heading of view 0 of each candidate's future panorama.
fn future_headings(f: &FuseConfig, sc: &StepContext) -> Vec<f64> {
    (0..sc.candidates.len())
        .map(|k| match f.headings {
            FutureHeadings::Agent => sc.agent_heading,
            FutureHeadings::Random => seeded_rng(&format!("future/{}/{}/{}/{k}", f.seed, sc.episode_id, sc.step))
                .random_range(0.0..std::f64::consts::TAU),
        })
        .collect()
}

/// The teacher's signals of one step: each candidate's geodesic distance to the goal, and
/// the candidate ETPNav's teacher picks (the smallest distance; ties to the lower index).
struct Teacher {
    distances: Vec<Option<f64>>,
    pick: Option<usize>,
}

impl Teacher {
    fn new(world: &crate::world::World, sc: &StepContext, goal: [f64; 3]) -> Result<Teacher> {
        let distances: Vec<Option<f64>> =
            sc.candidates.iter().map(|c| world.geodesic_distance(c.position, goal)).collect::<Result<_>>()?;
        let mut pick: Option<usize> = None;
        for (k, d) in distances.iter().enumerate() {
            if let Some(d) = d {
                if pick.is_none_or(|p| *d < distances[p].expect("picked ones have a distance")) {
                    pick = Some(k);
                }
            }
        }
        Ok(Teacher { distances, pick })
    }
}

/// The ghost-node features: the projected, L2-normalised CLIP embedding of every current
/// view that faces a candidate, keyed by (episode, step, view). One pass over the part;
/// views no candidate faces are not encoded.
fn ghost_features(
    enc: &ClipVision,
    cfg: &PipelineConfig,
    traj_path: &Path,
    contexts: &BTreeMap<(String, u32), StepContext>,
) -> Result<BTreeMap<(String, u32, u32), Vec<f32>>> {
    let wanted: BTreeSet<(String, u32, u32)> = contexts
        .values()
        .flat_map(|sc| {
            sc.candidates.iter().map(|c| (sc.episode_id.clone(), sc.step, nearest_view(c.angle, sc.views.len())))
        })
        .collect();
    let image = cfg.encoder.model.image;
    let mut out = BTreeMap::new();
    let mut row = 0usize;
    for batch in open_part(traj_path, dataset::spec("trajectories")?, cfg.encoder.batch_views.max(1))? {
        let batch = batch?;
        let views = decode_views(&batch, traj_path, row)?;
        row += views.len();
        let mut keys = Vec::new();
        let mut pixels = Vec::new();
        for v in views {
            let key = (v.episode_id, v.step, v.view);
            if wanted.contains(&key) {
                pixels.extend(clip_preprocess(
                    &v.rgb,
                    v.intrinsics.width as usize,
                    v.intrinsics.height as usize,
                    image,
                ));
                keys.push(key);
            }
        }
        if keys.is_empty() {
            continue;
        }
        let embeds = l2_normalise(&enc.forward(&enc.batch(pixels, keys.len())?)?.image_embeds)?.to_vec2::<f32>()?;
        out.extend(keys.into_iter().zip(embeds));
    }
    Ok(out)
}

/// What the fusion of one batch of candidates gives.
struct Fused {
    /// Per candidate: the future node.
    futures: Vec<Vec<f32>>,
    /// Per candidate: views × width, row-major.
    views: Vec<Vec<f32>>,
}

struct Fuser<'a> {
    cfg: &'a PipelineConfig,
    enc: &'a ClipVision,
    net: &'a FusionNet,
    volume: Option<&'a VolumeRenderer>,
    splatter: &'a Splatter,
    settings: SplatSettings,
}

impl Fuser<'_> {
    /// The future nodes of candidates `ks` of a step: their panoramas rendered, united per
    /// view, averaged and projected.
    #[allow(clippy::too_many_arguments)]
    fn fuse(
        &self,
        g: &Gaussians,
        fg: &Gaussians,
        m: &CloudIndex,
        sc: &StepContext,
        ks: &[usize],
        headings: &[f64],
    ) -> Result<Fused> {
        let f = &self.cfg.fuse;
        let hfov = self.cfg.camera.hfov_deg;
        let rig = Rig { views: f.views, ..self.cfg.rig() };
        let poses: Vec<Pose> = ks
            .iter()
            .flat_map(|&k| (0..f.views).map(move |v| (k, v)))
            .map(|(k, v)| rig.pose(sc.candidates[k].position, headings[k], v))
            .collect();
        let device = &self.enc.device;
        let (tokens, maps) = if f.uses_splat() {
            // φg1's input: I_g, through CLIP's preprocessing (which resizes it to the encoder's
            // input size unless it is that size already).
            let clip_side = self.cfg.encoder.model.image;
            let image = if f.image_size == 0 { clip_side as u32 } else { f.image_size };
            let intr = Intrinsics::from_hfov(image, image, hfov);
            let cams: Vec<SplatCamera> = poses.iter().map(|p| SplatCamera::from_pose(p, &intr)).collect();
            let mut pixels = Vec::with_capacity(cams.len() * 3 * clip_side * clip_side);
            for img in self.splatter.render_views(g, &cams, &self.settings)? {
                let rgb: Vec<u8> = img.colour.iter().map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
                pixels.extend(clip_preprocess(&rgb, image as usize, image as usize, clip_side));
            }
            let tokens = self.enc.forward(&self.enc.batch(pixels, cams.len())?)?.last_hidden;
            // F_g: the feature Gaussians splatted at the fusion's feature-map size.
            let side = f.fusion.feature_size as u32;
            let intr = Intrinsics::from_hfov(side, side, hfov);
            let cams: Vec<SplatCamera> = poses.iter().map(|p| SplatCamera::from_pose(p, &intr)).collect();
            let mut maps = Vec::with_capacity(cams.len() * fg.channels * (side * side) as usize);
            for img in self.splatter.render_views(fg, &cams, &self.settings)? {
                maps.extend(img.colour);
            }
            // H × W × D per view → D × H × W (channels first, as the patch embedding takes it).
            let maps = Tensor::from_vec(maps, (cams.len(), side as usize, side as usize, fg.channels), device)?
                .permute((0, 3, 1, 2))?
                .contiguous()?;
            (Some(tokens), Some(maps))
        } else {
            (None, None)
        };
        let nerf = match self.volume {
            Some(v) => {
                // One panorama at a time: a panorama's samples and neighbours are what memory
                // holds (about 0.4 GiB at the defaults), not the batch's.
                let intr = self.cfg.intrinsics();
                let mut parts = Vec::with_capacity(ks.len());
                for cams in poses.chunks(f.views as usize) {
                    let cams: Vec<(Pose, Intrinsics)> = cams.iter().map(|p| (*p, intr)).collect();
                    parts.push(v.render_indexed(m, &cams)?.embeddings.to_device(device)?);
                }
                Some(Tensor::cat(&parts, 0)?)
            }
            None => None,
        };
        let views = self.net.views(tokens.as_ref(), maps.as_ref(), nerf.as_ref(), f.branches)?;
        let width = views.dim(1)?;
        let views = views.reshape((ks.len(), f.views as usize, width))?;
        let futures = self.net.future_nodes(&views)?.to_vec2::<f32>()?;
        let views = views.flatten_from(1)?.to_vec2::<f32>()?;
        Ok(Fused { futures, views })
    }
}

/// How a feature Gaussian's descriptor is read off M_t (see [`descriptors`]):
/// `fuse.descriptor_neighbours` nearest points within `fuse.volume.query_radius` (the volume
/// branch's R). `fuse` splats them into F_g, `render` into its feature maps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DescriptorSettings {
    pub neighbours: usize,
    /// Metres.
    pub radius: f64,
}

impl DescriptorSettings {
    pub fn check(&self) -> Result<()> {
        if self.neighbours == 0 {
            bail!("fuse.descriptor_neighbours must be at least 1");
        }
        if !(self.radius.is_finite() && self.radius > 0.0) {
            bail!("fuse.volume.query_radius must be a positive number of metres (got {})", self.radius);
        }
        Ok(())
    }

    /// [`feature_gaussians`] with these settings.
    pub fn feature_gaussians(&self, g: &Gaussians, index: &CloudIndex) -> Gaussians {
        feature_gaussians(g, index, self.neighbours, self.radius)
    }
}

/// Descriptors of feature Gaussians at `means` (row-major N × M's width): the
/// inverse-distance-weighted mean feature of the `neighbours` nearest points of M within
/// `radius`, zero where none is that close (see the module doc).
pub fn descriptors(means: &[[f32; 3]], index: &CloudIndex, neighbours: usize, radius: f64) -> Vec<f32> {
    use rayon::prelude::*;
    let m = index.cloud;
    let d = m.width;
    let mut features = vec![0f32; means.len() * d];
    features.par_chunks_mut(d.max(1)).zip(means).for_each(|(out, mean)| {
        let p = mean.map(|x| x as f64);
        let near = index.nearest_within(&p, neighbours, radius);
        let w: Vec<f64> =
            near.iter().map(|&(dist, _)| 1.0 / dist.max(crate::render::volume::sampling::MIN_DISTANCE)).collect();
        let total: f64 = w.iter().sum();
        if total > 0.0 {
            for (&(_, i), w) in near.iter().zip(&w) {
                for (o, &x) in out.iter_mut().zip(m.feature(i as usize)) {
                    *o += (w / total * x as f64) as f32;
                }
            }
        }
    });
    features
}

/// Feature Gaussians: `g`'s geometry carrying [`descriptors`] from M.
pub fn feature_gaussians(g: &Gaussians, index: &CloudIndex, neighbours: usize, radius: f64) -> Gaussians {
    Gaussians {
        means: g.means.clone(),
        quats: g.quats.clone(),
        scales: g.scales.clone(),
        opacities: g.opacities.clone(),
        features: descriptors(&g.means, index, neighbours, radius),
        channels: index.cloud.width,
    }
}

struct Row<'a> {
    sc: &'a StepContext,
    candidate: u32,
    heading: f64,
    future: &'a [f32],
    ghost: &'a [f32],
    views: Option<&'a [f32]>,
    visited: bool,
    goal_distance: Option<f64>,
    teacher: bool,
}

/// Column buffers of the rows being written.
#[derive(Default)]
struct Rows {
    ids: Vec<String>,
    scenes: Vec<String>,
    splits: Vec<String>,
    steps: Vec<u32>,
    candidates: Vec<u32>,
    counts: Vec<u32>,
    angles: Vec<f32>,
    distances: Vec<f32>,
    positions: Vec<f32>,
    headings: Vec<f32>,
    future: Vec<f32>,
    ghost: Vec<f32>,
    /// The rows' view representations, row after row (fuse.keep_views; empty otherwise).
    views: Vec<f32>,
    view_lens: Vec<usize>,
    visited: Vec<bool>,
    goal: Vec<Option<f32>>,
    teacher: Vec<bool>,
}

impl Rows {
    fn len(&self) -> usize {
        self.ids.len()
    }

    fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    fn push(&mut self, r: Row) {
        let c = &r.sc.candidates[r.candidate as usize];
        self.ids.push(r.sc.episode_id.clone());
        self.scenes.push(r.sc.scene_id.clone());
        self.splits.push(r.sc.split.clone());
        self.steps.push(r.sc.step);
        self.candidates.push(r.candidate);
        self.counts.push(r.sc.candidates.len() as u32);
        self.angles.push(c.angle as f32);
        self.distances.push(c.distance as f32);
        self.positions.extend(c.position.map(|x| x as f32));
        self.headings.push(crate::geometry::wrap_angle(r.heading) as f32);
        self.future.extend_from_slice(r.future);
        self.ghost.extend_from_slice(r.ghost);
        if let Some(v) = r.views {
            self.views.extend_from_slice(v);
            self.view_lens.push(v.len());
        }
        self.visited.push(r.visited);
        self.goal.push(r.goal_distance.map(|d| d as f32));
        self.teacher.push(r.teacher);
    }

    fn finish(self, schema: arrow::datatypes::SchemaRef) -> Result<RecordBatch> {
        let spec = dataset::spec("future_nodes")?;
        let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
        let u = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
        let s = |v: &[String]| -> ArrayRef { Arc::new(StringArray::from_iter_values(v.iter())) };
        // The writer's schema carries the widths of this run.
        let sized = |name: &str, v: Vec<f32>| -> Result<ArrayRef> {
            fixed_size_list(schema.field_with_name(name)?.data_type(), f(v))
        };
        // fuse.keep_views holds for the whole run: every row has its views, or none has.
        let n = self.ids.len();
        let views = if self.view_lens.len() == n && n > 0 {
            list(spec_type(spec, "view_embeddings"), &self.view_lens, f(self.views))?
        } else {
            arrow::array::new_null_array(spec_type(spec, "view_embeddings"), n)
        };
        let columns: Vec<ArrayRef> = vec![
            s(&self.ids),
            s(&self.scenes),
            s(&self.splits),
            u(self.steps),
            u(self.candidates),
            u(self.counts),
            f(self.angles),
            f(self.distances),
            fixed_size_list(spec_type(spec, "position"), f(self.positions))?,
            f(self.headings),
            sized("future", self.future)?,
            sized("candidate_feature", self.ghost)?,
            views,
            Arc::new(BooleanArray::from(self.visited)),
            Arc::new(Float32Array::from(self.goal)),
            Arc::new(BooleanArray::from(self.teacher)),
        ];
        Ok(RecordBatch::try_new(schema, columns)?)
    }
}
