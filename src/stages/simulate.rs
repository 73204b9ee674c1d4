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
use crate::geometry::{Intrinsics, Pose};
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::sim::{self, episode::step_headings, Candidate};
use crate::world::{World, Worlds};

pub struct SimulateStage;

impl Stage for SimulateStage {
    fn name(&self) -> StageName {
        StageName::Simulate
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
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
            if let World::Capture(c) = world {
                // A capture's steps are its recorded frames, one view each.
                for (step, k) in c.step_frames().into_iter().enumerate() {
                    let frame = c.index.load_frame(k)?;
                    let t = frame.pose.translation;
                    let heading = crate::world::camera_heading(&frame.pose);
                    let view = RecordedView {
                        pose: frame.pose,
                        intrinsics: frame.intrinsics,
                        view_heading: heading,
                        rgb: &frame.rgb,
                        depth: &frame.depth,
                    };
                    let batch = step_batch(writer.schema(), ep, step as u32, ([t.x, t.y, t.z], heading), &[view], &[])?;
                    writer.write(&batch)?;
                    writer.flush()?;
                    progress.inc(1);
                }
                continue;
            }
            let headings = step_headings(ep.start_heading, &ep.reference_path);
            for (step, (&pos, &heading)) in ep.reference_path.iter().zip(&headings).enumerate() {
                let views = world.render_panorama(&rig, pos, heading)?;
                let cands = world.candidates(pos, heading, cfg.simulator.candidate_min, cfg.simulator.candidate_max)?;
                let batch = step_batch(
                    writer.schema(),
                    ep,
                    step as u32,
                    (pos, heading),
                    &rig_views(cfg, pos, heading, &views),
                    &cands,
                )?;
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

/// One recorded view of a step.
struct RecordedView<'a> {
    pose: Pose,
    intrinsics: Intrinsics,
    view_heading: f64,
    rgb: &'a [u8],
    depth: &'a [f32],
}

/// The rig's views at an agent pose.
fn rig_views<'a>(cfg: &PipelineConfig, pos: [f64; 3], heading: f64, views: &'a [sim::View]) -> Vec<RecordedView<'a>> {
    let rig = cfg.rig();
    views
        .iter()
        .enumerate()
        .map(|(v, view)| RecordedView {
            pose: rig.pose(pos, heading, v as u32),
            intrinsics: rig.intrinsics,
            view_heading: view_heading(heading, v as u32, rig.views),
            rgb: &view.rgb,
            depth: &view.depth,
        })
        .collect()
}

fn step_batch(
    schema: arrow::datatypes::SchemaRef,
    ep: &EpisodeRow,
    step: u32,
    (pos, heading): ([f64; 3], f64),
    views: &[RecordedView],
    cands: &[Candidate],
) -> Result<RecordBatch> {
    let spec = dataset::spec("trajectories")?;
    let n = views.len();
    let f32s = |f: &dyn Fn(&RecordedView) -> f64| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(views.iter().map(|v| f(v) as f32)))
    };
    let u32s =
        |f: &dyn Fn(&RecordedView) -> u32| -> ArrayRef { Arc::new(UInt32Array::from_iter_values(views.iter().map(f))) };
    let c2w: Vec<f32> = views.iter().flat_map(|v| v.pose.to_row_major()).collect();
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
    let pixels: Vec<usize> = views.iter().map(|v| (v.intrinsics.width * v.intrinsics.height) as usize).collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![ep.episode_id.as_str(); n])),
        Arc::new(StringArray::from(vec![ep.scene_id.as_str(); n])),
        Arc::new(StringArray::from(vec![ep.split.as_str(); n])),
        Arc::new(UInt32Array::from(vec![step; n])),
        Arc::new(UInt32Array::from_iter_values(0..n as u32)),
        fixed_size_list(spec_type(spec, "c2w"), Arc::new(Float32Array::from(c2w)))?,
        fixed_size_list(spec_type(spec, "agent_position"), Arc::new(Float32Array::from(agent)))?,
        Arc::new(Float32Array::from(vec![heading as f32; n])),
        f32s(&|v| v.view_heading),
        f32s(&|v| v.intrinsics.fx),
        f32s(&|v| v.intrinsics.fy),
        f32s(&|v| v.intrinsics.cx),
        f32s(&|v| v.intrinsics.cy),
        u32s(&|v| v.intrinsics.width),
        u32s(&|v| v.intrinsics.height),
        f32s(&|v| v.intrinsics.hfov_deg()),
        list(
            spec_type(spec, "rgb"),
            &pixels.iter().map(|p| 3 * p).collect::<Vec<_>>(),
            Arc::new(UInt8Array::from(rgb)),
        )?,
        list(spec_type(spec, "depth"), &pixels, Arc::new(Float32Array::from(depth)))?,
        list(cand_type, &vec![cands.len(); n], cand_values)?,
    ];
    let batch = RecordBatch::try_new(schema, columns)?;
    debug_assert_eq!(batch.column(0).len(), n);
    Ok(batch)
}
