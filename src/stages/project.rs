//! `project` stage (`trajectories` → `point_cloud`): every valid depth pixel of every view
//! becomes a world point with its colour (paper Eq. 1). Each step's points are stored
//! once; B_t is the union of an episode's rows with step ≤ t (Eq. 2).

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::{bail, Result};
use arrow::array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array, UInt8Array};
use rayon::prelude::*;

use crate::dataset::trajectories::{decode_views, ViewRow};
use crate::dataset::{self, open_part, PartWriter};
use crate::geometry::{pixel_to_world, valid_depth};
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;

pub struct ProjectStage;

/// Points of one step, column-wise.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct StepPoints {
    pub view: Vec<u32>,
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
}

impl StepPoints {
    fn extend(&mut self, o: StepPoints) {
        self.view.extend(o.view);
        self.xyz.extend(o.xyz);
        self.rgb.extend(o.rgb);
    }
    pub fn len(&self) -> usize {
        self.xyz.len()
    }
    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }
}

/// Projects one view: (points in row-major pixel order, number of invalid depth pixels).
pub fn project_view(v: &ViewRow, max_depth: f64) -> (StepPoints, u64) {
    let (w, h) = (v.intrinsics.width, v.intrinsics.height);
    let mut out = StepPoints::default();
    let mut invalid = 0;
    for i in 0..h {
        for j in 0..w {
            let k = (i * w + j) as usize;
            let d = v.depth[k];
            if !valid_depth(d, max_depth) {
                invalid += 1;
                continue;
            }
            let p = pixel_to_world(&v.intrinsics, &v.pose, j, i, d as f64);
            out.view.push(v.view);
            out.xyz.push([p.x as f32, p.y as f32, p.z as f32]);
            out.rgb.push([v.rgb[3 * k], v.rgb[3 * k + 1], v.rgb[3 * k + 2]]);
        }
    }
    (out, invalid)
}

/// The camera centre and the world points (with colours) of the panorama the simulator
/// renders at an agent pose, as `simulate` + `project` make them for one step (views in
/// order, row-major pixels, valid depth only; no voxel downsampling). For tests and benchmarks that need a real
/// episode's B_t without files.
pub fn simulated_step_points(
    scene: &crate::sim::Scene,
    rig: &crate::sim::Rig,
    position: [f64; 3],
    heading: f64,
) -> ([f64; 3], Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let views = crate::sim::render_panorama(scene, rig, position, heading);
    let mut xyz = Vec::new();
    let mut rgb = Vec::new();
    for (v, view) in views.into_iter().enumerate() {
        let row = ViewRow {
            episode_id: String::new(),
            step: 0,
            view: v as u32,
            pose: rig.pose(position, heading, v as u32),
            intrinsics: rig.intrinsics,
            rgb: view.rgb,
            depth: view.depth,
        };
        let (points, _) = project_view(&row, rig.max_depth);
        xyz.extend(points.xyz);
        rgb.extend(points.rgb);
    }
    let t = rig.pose(position, heading, 0).translation;
    ([t.x, t.y, t.z], xyz, rgb)
}

/// Voxel downsampling: one point per occupied voxel, at the mean position with the mean
/// colour, labelled with the lowest view that saw it; voxels in order of first occurrence.
pub fn voxel_downsample(points: &StepPoints, size: f64) -> StepPoints {
    let mut index: HashMap<(i64, i64, i64), usize> = HashMap::new();
    let mut acc: Vec<([f64; 3], [u32; 3], u32, u32)> = Vec::new();
    for k in 0..points.len() {
        let p = points.xyz[k];
        let key = (
            (p[0] as f64 / size).floor() as i64,
            (p[1] as f64 / size).floor() as i64,
            (p[2] as f64 / size).floor() as i64,
        );
        let slot = *index.entry(key).or_insert_with(|| {
            acc.push(([0.0; 3], [0; 3], u32::MAX, 0));
            acc.len() - 1
        });
        let a = &mut acc[slot];
        for c in 0..3 {
            a.0[c] += p[c] as f64;
            a.1[c] += points.rgb[k][c] as u32;
        }
        a.2 = a.2.min(points.view[k]);
        a.3 += 1;
    }
    let mut out = StepPoints::default();
    for (sum, col, view, n) in acc {
        let nf = n as f64;
        out.xyz.push([(sum[0] / nf) as f32, (sum[1] / nf) as f32, (sum[2] / nf) as f32]);
        out.rgb.push([0, 1, 2].map(|c| ((col[c] as f64 / nf).round()) as u8));
        out.view.push(view);
    }
    out
}

impl Stage for ProjectStage {
    fn name(&self) -> StageName {
        StageName::Project
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["trajectories"]
    }
    fn output(&self) -> &'static str {
        "point_cloud"
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "project": cfg.project, "max_depth": cfg.camera.max_depth })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let cfg = ctx.config;
        let input = ctx.input(0);
        let in_spec = dataset::spec("trajectories")?;
        let out_spec = dataset::spec("point_cloud")?;
        let total_rows = parquet_rows(input)?;
        let reader = open_part(input, in_spec, cfg.camera.views as usize)?;
        let mut writer = PartWriter::create(&ctx.output, out_spec, 1 << 20)?;
        let mut progress = Progress::new(format!("project {}/{}", ctx.shard, ctx.shards), total_rows, "views");
        let max_depth = cfg.camera.max_depth;
        let voxel = cfg.project.voxel_size;

        let mut pending: Vec<ViewRow> = Vec::new();
        let mut row = 0usize;
        let mut invalid_total = 0u64;
        let mut raw_points = 0u64;
        let mut last_key: Option<(String, u32, u32)> = None;
        let flush =
            |group: &mut Vec<ViewRow>, writer: &mut PartWriter, invalid_total: &mut u64, raw: &mut u64| -> Result<()> {
                if group.is_empty() {
                    return Ok(());
                }
                let parts: Vec<(StepPoints, u64)> = group.par_iter().map(|v| project_view(v, max_depth)).collect();
                let mut pts = StepPoints::default();
                for (p, inv) in parts {
                    *invalid_total += inv;
                    pts.extend(p);
                }
                *raw += pts.len() as u64;
                if voxel > 0.0 {
                    pts = voxel_downsample(&pts, voxel);
                }
                let batch = points_batch(writer.schema(), &group[0].episode_id, group[0].step, &pts)?;
                writer.write(&batch)?;
                group.clear();
                Ok(())
            };
        for batch in reader {
            let batch = batch?;
            let views = decode_views(&batch, input, row)?;
            for v in views {
                // Rows must come sorted by (episode, step, view): B_t is built from them.
                let key = (v.episode_id.clone(), v.step, v.view);
                if let Some(prev) = &last_key {
                    if key <= *prev {
                        bail!(
                            "{}: row {row}: rows are not sorted by (episode_id, step, view): ({}, {}, {}) after ({}, {}, {})",
                            input.display(), key.0, key.1, key.2, prev.0, prev.1, prev.2
                        );
                    }
                }
                let same_step = pending.first().is_some_and(|p| p.episode_id == v.episode_id && p.step == v.step);
                if !same_step {
                    flush(&mut pending, &mut writer, &mut invalid_total, &mut raw_points)?;
                }
                last_key = Some(key);
                pending.push(v);
                row += 1;
                progress.inc(1);
            }
        }
        flush(&mut pending, &mut writer, &mut invalid_total, &mut raw_points)?;
        progress.finish();
        let info = writer.finish()?;
        let stats = [
            ("views".to_string(), row as u64),
            ("invalid_depth".to_string(), invalid_total),
            ("points_before_voxel".to_string(), raw_points),
        ]
        .into();
        Ok(ShardOutput { info, stats, device: None })
    }
}

fn parquet_rows(path: &std::path::Path) -> Result<u64> {
    let file = std::fs::File::open(path)?;
    let meta =
        parquet::file::reader::FileReader::metadata(&parquet::file::reader::SerializedFileReader::new(file)?).clone();
    Ok(meta.file_metadata().num_rows() as u64)
}

fn points_batch(
    schema: arrow::datatypes::SchemaRef,
    episode_id: &str,
    step: u32,
    p: &StepPoints,
) -> Result<RecordBatch> {
    let n = p.len();
    let coord = |c: usize| -> ArrayRef { Arc::new(Float32Array::from_iter_values(p.xyz.iter().map(|v| v[c]))) };
    let colour = |c: usize| -> ArrayRef { Arc::new(UInt8Array::from_iter_values(p.rgb.iter().map(|v| v[c]))) };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec![episode_id; n])),
        Arc::new(UInt32Array::from(vec![step; n])),
        Arc::new(UInt32Array::from(p.view.clone())),
        coord(0),
        coord(1),
        coord(2),
        colour(0),
        colour(1),
        colour(2),
    ];
    Ok(RecordBatch::try_new(schema, columns)?)
}
