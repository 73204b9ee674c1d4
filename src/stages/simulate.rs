//! `simulate` stage (`episodes` → `trajectories`): renders every step's RGB-D panorama
//! in the episode's world (a simulator house or a mesh scene) and lists the candidate
//! waypoints at that step.

use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use arrow::array::{Array, ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array, UInt8Array};

use crate::dataset::arrays::{fixed_size_list, item_type, list, spec_type, structs};
use crate::dataset::episodes::{read_episodes, EpisodeRow};
use crate::dataset::{self, PartWriter};
use crate::geometry::view_heading;
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::sim::{self, episode::step_headings, Candidate};
use crate::world::Worlds;

pub struct SimulateStage;

impl Stage for SimulateStage {
    fn name(&self) -> StageName {
        StageName::Simulate
    }
    fn inputs(&self) -> &'static [&'static str] {
        &["episodes"]
    }
    fn output(&self) -> &'static str {
        "trajectories"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        crate::world::preflight(cfg)
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "world": crate::world::world_config(cfg), "camera": cfg.camera })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let input = ctx.input(0);
        let episodes = read_episodes(input)?;
        let rig = cfg.rig();
        let spec = dataset::spec("trajectories")?;
        let mut writer = PartWriter::create(&ctx.output, spec, rig.views as usize)?;
        let total_steps: usize = episodes.iter().map(|e| e.reference_path.len()).sum();
        let mut progress = Progress::new(format!("simulate {}/{}", ctx.shard, ctx.shards), total_steps as u64, "steps");
        let mut worlds = Worlds::new(cfg);
        for (row, ep) in episodes.iter().enumerate() {
            let world = worlds
                .get(&ep.scene_id)
                .map_err(|e| anyhow!("{}: row {row} (episode {}): {e:#}", input.display(), ep.episode_id))?;
            let headings = step_headings(ep.start_heading, &ep.reference_path);
            for (step, (&pos, &heading)) in ep.reference_path.iter().zip(&headings).enumerate() {
                let views = world.render_panorama(&rig, pos, heading)?;
                let cands = world.candidates(pos, heading, cfg.simulator.candidate_min, cfg.simulator.candidate_max)?;
                let batch = step_batch(writer.schema(), cfg, ep, step as u32, pos, heading, &views, &cands)?;
                writer.write(&batch)?;
                writer.flush()?;
                progress.inc(1);
            }
        }
        progress.finish();
        let info = writer.finish()?;
        let stats = [("episodes".to_string(), episodes.len() as u64), ("steps".to_string(), total_steps as u64)].into();
        Ok(ShardOutput { info, stats, device: None })
    }
}

#[allow(clippy::too_many_arguments)]
fn step_batch(
    schema: arrow::datatypes::SchemaRef,
    cfg: &PipelineConfig,
    ep: &EpisodeRow,
    step: u32,
    pos: [f64; 3],
    heading: f64,
    views: &[sim::View],
    cands: &[Candidate],
) -> Result<RecordBatch> {
    let spec = dataset::spec("trajectories")?;
    let rig = cfg.rig();
    let intr = rig.intrinsics;
    let n = views.len();
    let f32s = |v: f32| -> ArrayRef { Arc::new(Float32Array::from(vec![v; n])) };
    let u32s = |v: u32| -> ArrayRef { Arc::new(UInt32Array::from(vec![v; n])) };
    let c2w: Vec<f32> = (0..n as u32).flat_map(|v| rig.pose(pos, heading, v).to_row_major()).collect();
    let agent: Vec<f32> = (0..n).flat_map(|_| pos.map(|x| x as f32)).collect();
    let rgb: Vec<u8> = views.iter().flat_map(|v| v.rgb.iter().copied()).collect();
    let depth: Vec<f32> = views.iter().flat_map(|v| v.depth.iter().copied()).collect();
    let cand_type = spec_type(spec, "candidates");
    let cand_struct = item_type(cand_type);
    let arrow::datatypes::DataType::Struct(cand_fields) = cand_struct else {
        bail!("internal: candidates are structs")
    };
    let angle: Vec<f32> = (0..n).flat_map(|_| cands.iter().map(|c| c.angle as f32)).collect();
    let dist: Vec<f32> = (0..n).flat_map(|_| cands.iter().map(|c| c.distance as f32)).collect();
    let cpos: Vec<f32> = (0..n).flat_map(|_| cands.iter().flat_map(|c| c.position.map(|x| x as f32))).collect();
    let position_type = cand_fields[2].data_type();
    let cand_values = structs(
        cand_struct,
        vec![
            Arc::new(Float32Array::from(angle)),
            Arc::new(Float32Array::from(dist)),
            fixed_size_list(position_type, Arc::new(Float32Array::from(cpos)))?,
        ],
    )?;
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![ep.episode_id.as_str(); n])),
        Arc::new(StringArray::from(vec![ep.scene_id.as_str(); n])),
        Arc::new(StringArray::from(vec![ep.split.as_str(); n])),
        u32s(step),
        Arc::new(UInt32Array::from_iter_values(0..n as u32)),
        fixed_size_list(spec_type(spec, "c2w"), Arc::new(Float32Array::from(c2w)))?,
        fixed_size_list(spec_type(spec, "agent_position"), Arc::new(Float32Array::from(agent)))?,
        f32s(heading as f32),
        Arc::new(Float32Array::from_iter_values((0..n as u32).map(|v| view_heading(heading, v, rig.views) as f32))),
        f32s(intr.fx as f32),
        f32s(intr.fy as f32),
        f32s(intr.cx as f32),
        f32s(intr.cy as f32),
        u32s(intr.width),
        u32s(intr.height),
        f32s(cfg.camera.hfov_deg as f32),
        list(
            spec_type(spec, "rgb"),
            &vec![(intr.width * intr.height * 3) as usize; n],
            Arc::new(UInt8Array::from(rgb)),
        )?,
        list(
            spec_type(spec, "depth"),
            &vec![(intr.width * intr.height) as usize; n],
            Arc::new(Float32Array::from(depth)),
        )?,
        list(cand_type, &vec![cands.len(); n], cand_values)?,
    ];
    let batch = RecordBatch::try_new(schema, columns)?;
    debug_assert_eq!(batch.column(0).len(), n);
    Ok(batch)
}
