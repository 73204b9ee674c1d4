//! `simulate` stage (`episodes` → `trajectories`): renders every step's RGB-D panorama
//! in the embedded simulator and lists the candidate waypoints at that step.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray, UInt32Array, UInt8Array,
};

use super::episodes::{scene_house, scene_index};
use crate::dataset::arrays::{fixed_size_list, item_type, list, spec_type, structs};
use crate::dataset::{self, column, read_part, PartWriter};
use crate::geometry::view_heading;
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::sim::{self, candidates, episode::step_headings, render_panorama, Candidate, House};

pub struct SimulateStage;

/// An episode as the `episodes` dataset records it.
#[derive(Debug, Clone)]
pub struct EpisodeRow {
    pub episode_id: String,
    pub scene_id: String,
    pub split: String,
    pub reference_path: Vec<[f64; 3]>,
    pub start_heading: f64,
}

/// Reads the rows of an `episodes` part.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>> {
    let spec = dataset::spec("episodes")?;
    let mut out = Vec::new();
    for batch in read_part(path, spec)? {
        let ids = column::<StringArray>(&batch, "episode_id", path)?;
        let scenes = column::<StringArray>(&batch, "scene_id", path)?;
        let splits = column::<StringArray>(&batch, "split", path)?;
        let paths = column::<ListArray>(&batch, "reference_path", path)?;
        let headings = column::<Float32Array>(&batch, "start_heading", path)?;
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
            out.push(EpisodeRow {
                episode_id: ids.value(r).to_string(),
                scene_id: scenes.value(r).to_string(),
                split: splits.value(r).to_string(),
                reference_path,
                start_heading: h as f64,
            });
        }
    }
    Ok(out)
}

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
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "simulator": cfg.simulator, "camera": cfg.camera })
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
        let mut houses: BTreeMap<u32, House> = BTreeMap::new();
        for (row, ep) in episodes.iter().enumerate() {
            let k = scene_index(cfg, &ep.scene_id).ok_or_else(|| {
                anyhow!(
                    "{}: row {row}: scene '{}' is not one of this pipeline's simulator scenes (simulator.seed = {}, scenes = {})",
                    input.display(),
                    ep.scene_id,
                    cfg.simulator.seed,
                    cfg.simulator.scenes
                )
            })?;
            let house = houses.entry(k).or_insert_with(|| scene_house(cfg, k));
            let headings = step_headings(ep.start_heading, &ep.reference_path);
            for (step, (&pos, &heading)) in ep.reference_path.iter().zip(&headings).enumerate() {
                let views = render_panorama(&house.scene, &rig, pos, heading);
                let cands = candidates(house, pos, heading, cfg.simulator.candidate_min, cfg.simulator.candidate_max);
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
