//! `episodes` stage (no input → `episodes`): plans the simulator's houses and episodes.
//!
//! Planning is cheap (floor plans and grid paths), so every shard plans all scenes and
//! keeps the episodes that hash to it; the `simulate` stage re-derives the houses the same
//! way from the same config.

use std::sync::Arc;

use anyhow::Result;
use arrow::array::{ArrayRef, Float32Array, Int64Array, RecordBatch, StringArray, UInt32Array};

use crate::dataset::arrays::{fixed_size_list, item_type, list, spec_type};
use crate::dataset::{self, PartWriter};
use crate::pipeline::{shard_of, PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::sim::episode::step_headings;
use crate::world::simulator::{plan_scene, scene_house, PlannedEpisode};

pub struct EpisodesStage;

impl Stage for EpisodesStage {
    fn name(&self) -> StageName {
        StageName::Episodes
    }
    fn inputs(&self) -> &'static [&'static str] {
        &[]
    }
    fn output(&self) -> &'static str {
        "episodes"
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "simulator": cfg.simulator })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let mut mine = Vec::new();
        for k in 0..cfg.simulator.scenes as u32 {
            let house = scene_house(cfg, k);
            for e in plan_scene(cfg, k, &house)? {
                if shard_of(&e.episode_id, ctx.shards) == ctx.shard {
                    mine.push(e);
                }
            }
        }
        mine.sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
        let spec = dataset::spec("episodes")?;
        let mut writer = PartWriter::create(&ctx.output, spec, 65536)?;
        let batch = episodes_batch(&mine, cfg, writer.schema())?;
        writer.write(&batch)?;
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats: [("episodes".to_string(), mine.len() as u64)].into(), device: None })
    }
}

fn episodes_batch(
    eps: &[PlannedEpisode],
    cfg: &PipelineConfig,
    schema: arrow::datatypes::SchemaRef,
) -> Result<RecordBatch> {
    let spec = dataset::spec("episodes")?;
    let strings = |f: &dyn Fn(&PlannedEpisode) -> String| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(eps.iter().map(f)))
    };
    let point3 = |f: &dyn Fn(&PlannedEpisode) -> [f64; 3], name: &str| -> Result<ArrayRef> {
        let vals: Vec<f32> = eps.iter().flat_map(|e| f(e).map(|v| v as f32)).collect();
        fixed_size_list(spec_type(spec, name), Arc::new(Float32Array::from(vals)))
    };
    let path_type = spec_type(spec, "reference_path");
    let lengths: Vec<usize> = eps.iter().map(|e| e.episode.waypoints.len()).collect();
    let flat: Vec<f32> =
        eps.iter().flat_map(|e| e.episode.waypoints.iter().flat_map(|w| w.map(|v| v as f32))).collect();
    let points = fixed_size_list(item_type(path_type), Arc::new(Float32Array::from(flat)))?;
    let columns: Vec<ArrayRef> = vec![
        strings(&|e| e.episode_id.clone()),
        strings(&|e| e.scene_id.clone()),
        strings(&|_| cfg.simulator.split.clone()),
        strings(&|e| e.episode.instruction.clone()),
        list(path_type, &lengths, points)?,
        point3(&|e| e.episode.waypoints[0], "start_position")?,
        Arc::new(Float32Array::from_iter_values(eps.iter().map(|e| e.episode.headings[0] as f32))),
        point3(&|e| *e.episode.waypoints.last().unwrap(), "goal_position")?,
        Arc::new(Float32Array::from_iter_values(eps.iter().map(|_| cfg.simulator.goal_radius as f32))),
        Arc::new(Float32Array::from_iter_values(eps.iter().map(|e| e.episode.geodesic_distance as f32))),
        Arc::new(UInt32Array::from_iter_values(eps.iter().map(|e| e.episode.waypoints.len() as u32))),
        strings(&|_| "en-US".to_string()),
        Arc::new(Int64Array::new_null(eps.len())),
        Arc::new(StringArray::new_null(eps.len())),
        Arc::new(StringArray::new_null(eps.len())),
    ];
    debug_assert!(eps.iter().all(|e| step_headings(e.episode.headings[0], &e.episode.waypoints) == e.episode.headings));
    Ok(RecordBatch::try_new(schema, columns)?)
}
