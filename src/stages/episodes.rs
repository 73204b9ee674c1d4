//! `episodes` stage (no input → `episodes`): the episodes of the pipeline's world: planned
//! in the simulator's houses, or read from VLN-CE episode files (R2R-CE, RxR-CE) for mesh
//! worlds.
//!
//! Both are cheap next to rendering, so every shard reads or plans all episodes and keeps
//! those whose id hashes to it; the `simulate` stage rebuilds the worlds from the same
//! config.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use arrow::array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray, UInt32Array};

use crate::dataset::arrays::{fixed_size_list, item_type, list, spec_type};
use crate::dataset::{self, PartWriter};
use crate::pipeline::{
    shard_of, MissingScenes, PipelineConfig, ShardContext, ShardOutput, Stage, StageName, WorldKind,
};
use crate::sim::episode::step_headings;
use crate::world::simulator::{plan_scene, scene_house};
use crate::world::{scene_file, vlnce};

/// One row of the `episodes` dataset.
#[derive(Debug, Clone)]
pub struct EpisodeRecord {
    pub episode_id: String,
    pub scene_id: String,
    pub split: String,
    pub instruction: String,
    pub reference_path: Vec<[f64; 3]>,
    pub start_heading: f64,
    pub goal_position: [f64; 3],
    pub goal_radius: f64,
    pub geodesic_distance: f64,
    pub language: String,
    pub trajectory_id: Option<i64>,
    pub instruction_id: Option<String>,
    pub source_file: Option<String>,
}

/// The simulator's episodes, every scene, in id order.
fn simulator_episodes(cfg: &PipelineConfig) -> Result<Vec<EpisodeRecord>> {
    let mut out = Vec::new();
    for k in 0..cfg.simulator.scenes as u32 {
        let house = scene_house(cfg, k);
        for e in plan_scene(cfg, k, &house)? {
            debug_assert!(step_headings(e.episode.headings[0], &e.episode.waypoints) == e.episode.headings);
            out.push(EpisodeRecord {
                episode_id: e.episode_id,
                scene_id: e.scene_id,
                split: cfg.simulator.split.clone(),
                instruction: e.episode.instruction.clone(),
                start_heading: e.episode.headings[0],
                goal_position: *e.episode.waypoints.last().expect("a planned path has waypoints"),
                goal_radius: cfg.simulator.goal_radius,
                geodesic_distance: e.episode.geodesic_distance,
                reference_path: e.episode.waypoints,
                language: "en-US".into(),
                trajectory_id: None,
                instruction_id: None,
                source_file: None,
            });
        }
    }
    Ok(out)
}

/// The episodes of the configured VLN-CE splits. An episode id is
/// `{split}-{scan}-{episode_id}`: VLN-CE numbers episodes per split, and with the scan in
/// the id a part (sorted by id) visits its scenes one after another, so later stages hold
/// one scene at a time. Returns (episodes, episodes left out for a missing
/// scene file).
fn vlnce_episodes(cfg: &PipelineConfig) -> Result<(Vec<EpisodeRecord>, u64)> {
    let v = &cfg.vlnce;
    let filter = vlnce::EpisodeFilter {
        scenes: (!v.scenes.is_empty()).then(|| v.scenes.clone()),
        limit: (v.limit > 0).then_some(v.limit as usize),
    };
    let mut out = Vec::new();
    let mut missing = 0u64;
    for split in &v.splits {
        let files = split_files(cfg, split)?;
        let episodes = vlnce::load_split(&files, &filter)?;
        let file = files.episodes;
        for (index, e) in episodes.into_iter().enumerate() {
            let scene = scene_file(cfg, &e.scene_id);
            if !scene.is_file() {
                match cfg.world.missing_scenes {
                    MissingScenes::Skip => {
                        missing += 1;
                        continue;
                    }
                    MissingScenes::Error => bail!(
                        "{}: episode {} (index {index} after filtering): scene file {} is missing (get the scenes into world.scenes_dir, or set world.missing_scenes = \"skip\")",
                        file.display(),
                        e.episode_id,
                        scene.display()
                    ),
                }
            }
            out.push(EpisodeRecord {
                episode_id: format!("{split}-{}-{}", vlnce::scan_name(&e.scene_id), e.episode_id),
                scene_id: e.scene_id,
                split: split.clone(),
                instruction: e.instruction_text,
                start_heading: e.start_heading,
                goal_position: e.goal_position,
                goal_radius: e.goal_radius,
                geodesic_distance: e.geodesic_distance.unwrap_or(f64::NAN),
                reference_path: e.reference_path,
                language: e.language.unwrap_or_else(|| "en-US".into()),
                trajectory_id: e.trajectory_id,
                instruction_id: e.instruction_id,
                source_file: Some(file_name(&file)),
            });
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    for e in &out {
        if !seen.insert(e.episode_id.as_str()) {
            bail!(
                "{}: episode id {} appears twice (is a split listed twice in vlnce.splits?)",
                v.path.display(),
                e.episode_id
            );
        }
    }
    Ok((out, missing))
}

/// A capture is one episode whose steps are its frames (held-out frames excluded); the
/// agent is where each camera is.
fn capture_episode(cfg: &PipelineConfig) -> Result<Vec<EpisodeRecord>> {
    let c = crate::world::open_capture(cfg)?;
    let id = crate::world::capture_episode_id(&c.index);
    let steps = c.step_frames();
    if steps.is_empty() {
        bail!("capture.path: every frame is held out (capture.holdout_every = {})", cfg.capture.holdout_every);
    }
    let path: Vec<[f64; 3]> = steps
        .iter()
        .map(|&k| {
            let t = c.index.frames[k].pose.translation;
            [t.x, t.y, t.z]
        })
        .collect();
    let length: f64 = path.windows(2).map(|w| ((0..3).map(|a| (w[1][a] - w[0][a]).powi(2)).sum::<f64>()).sqrt()).sum();
    Ok(vec![EpisodeRecord {
        episode_id: id.clone(),
        scene_id: id,
        split: "capture".into(),
        instruction: String::new(),
        start_heading: crate::world::camera_heading(&c.index.frames[steps[0]].pose),
        goal_position: *path.last().expect("a step"),
        goal_radius: cfg.simulator.goal_radius,
        geodesic_distance: length,
        reference_path: path,
        language: "en-US".into(),
        trajectory_id: None,
        instruction_id: None,
        source_file: c.index.frames.first().and_then(|f| f.rgb_path.parent()).map(file_name),
    }])
}

/// The episode file (and gt file) of one configured split. `vlnce.path` may also be one
/// episode file, which then is the one split named in `vlnce.splits`.
fn split_files(cfg: &PipelineConfig, split: &str) -> Result<vlnce::SplitFiles> {
    let v = &cfg.vlnce;
    if v.path.is_file() {
        if v.splits.len() != 1 {
            bail!(
                "vlnce.path {} is one episode file: name its one split in vlnce.splits (it names {})",
                v.path.display(),
                v.splits.len()
            );
        }
        return Ok(vlnce::SplitFiles { episodes: v.path.clone(), gt: None });
    }
    vlnce::split_files(&v.path, split).map_err(|e| anyhow::anyhow!("vlnce.path: {e:#}"))
}

/// A file's name as recorded in the dataset (not the machine's path to it).
fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(|| path.display().to_string(), |n| n.to_string_lossy().into_owned())
}

pub struct EpisodesStage;

impl Stage for EpisodesStage {
    fn name(&self) -> StageName {
        StageName::Episodes
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &[]
    }
    fn output(&self) -> &'static str {
        "episodes"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        crate::world::preflight(cfg)?;
        if cfg.world.kind == WorldKind::Mesh {
            for split in &cfg.vlnce.splits {
                split_files(cfg, split)?;
            }
        }
        Ok(())
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        match cfg.world.kind {
            WorldKind::Simulator => serde_json::json!({ "simulator": cfg.simulator }),
            WorldKind::Mesh => serde_json::json!({ "world": cfg.world, "vlnce": cfg.vlnce }),
            WorldKind::Capture => serde_json::json!({ "capture": cfg.capture }),
        }
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let (all, missing) = match cfg.world.kind {
            WorldKind::Simulator => (simulator_episodes(cfg)?, 0),
            WorldKind::Mesh => vlnce_episodes(cfg)?,
            WorldKind::Capture => (capture_episode(cfg)?, 0),
        };
        let mut mine: Vec<EpisodeRecord> =
            all.into_iter().filter(|e| shard_of(&e.episode_id, ctx.shards) == ctx.shard).collect();
        mine.sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
        let spec = dataset::spec("episodes")?;
        let mut writer = PartWriter::create(&ctx.output, spec, 65536)?;
        let batch = episodes_batch(&mine, writer.schema())?;
        writer.write(&batch)?;
        let info = writer.finish()?;
        let mut stats: std::collections::BTreeMap<String, u64> = [("episodes".to_string(), mine.len() as u64)].into();
        if missing > 0 {
            stats.insert("skipped_missing_scene".into(), missing);
        }
        Ok(ShardOutput { info, stats, device: None })
    }
}

fn episodes_batch(eps: &[EpisodeRecord], schema: arrow::datatypes::SchemaRef) -> Result<RecordBatch> {
    let spec = dataset::spec("episodes")?;
    let strings = |f: &dyn Fn(&EpisodeRecord) -> String| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(eps.iter().map(f)))
    };
    let point3 = |f: &dyn Fn(&EpisodeRecord) -> [f64; 3], name: &str| -> Result<ArrayRef> {
        let vals: Vec<f32> = eps.iter().flat_map(|e| f(e).map(|v| v as f32)).collect();
        fixed_size_list(spec_type(spec, name), Arc::new(Float32Array::from(vals)))
    };
    let path_type = spec_type(spec, "reference_path");
    let lengths: Vec<usize> = eps.iter().map(|e| e.reference_path.len()).collect();
    let flat: Vec<f32> = eps.iter().flat_map(|e| e.reference_path.iter().flat_map(|w| w.map(|v| v as f32))).collect();
    let points = fixed_size_list(item_type(path_type), Arc::new(Float32Array::from(flat)))?;
    let floats = |f: &dyn Fn(&EpisodeRecord) -> f64| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(eps.iter().map(|e| f(e) as f32)))
    };
    let columns: Vec<ArrayRef> = vec![
        strings(&|e| e.episode_id.clone()),
        strings(&|e| e.scene_id.clone()),
        strings(&|e| e.split.clone()),
        strings(&|e| e.instruction.clone()),
        list(path_type, &lengths, points)?,
        point3(&|e| e.reference_path[0], "start_position")?,
        floats(&|e| e.start_heading),
        point3(&|e| e.goal_position, "goal_position")?,
        floats(&|e| e.goal_radius),
        floats(&|e| e.geodesic_distance),
        Arc::new(UInt32Array::from_iter_values(eps.iter().map(|e| e.reference_path.len() as u32))),
        strings(&|e| e.language.clone()),
        Arc::new(Int64Array::from_iter(eps.iter().map(|e| e.trajectory_id))),
        Arc::new(StringArray::from_iter(eps.iter().map(|e| e.instruction_id.clone()))),
        Arc::new(StringArray::from_iter(eps.iter().map(|e| e.source_file.clone()))),
    ];
    Ok(RecordBatch::try_new(schema, columns)?)
}
