//! `stq` stage (`point_cloud`, with the cameras of `trajectories` → `primitives`):
//! Search-Then-Query sampling of B_t at every step (paper Eq. 4–5), incrementally per
//! episode (`stq::IncrementalStq`: each step costs about its new points, not all of B_t),
//! stored as step intervals (`dataset::intervals`: each primitive once per run of steps
//! with unchanged values).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use arrow::array::{ArrayRef, BooleanArray, Float32Array, RecordBatch, StringArray, UInt32Array, UInt8Array};

use crate::dataset::intervals::IntervalWriter;
use crate::dataset::trajectories::read_step_context;
use crate::dataset::{self, column, open_part, PartWriter};
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;
use crate::stq::{IncrementalStq, StqParams, StqResult};

pub struct StqStage;

/// An episode's accumulated points: B_t grows step by step. Positions live in the sampler;
/// `new` holds the current step's until it is sampled.
struct Accumulated {
    sampler: IncrementalStq,
    new: Vec<[f32; 3]>,
    rgb: Vec<[u8; 3]>,
    step: Vec<u32>,
}

impl Accumulated {
    fn new(params: &StqParams) -> Self {
        Accumulated { sampler: IncrementalStq::new(params), new: Vec::new(), rgb: Vec::new(), step: Vec::new() }
    }
}

impl Stage for StqStage {
    fn name(&self) -> StageName {
        StageName::Stq
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["point_cloud", "trajectories"]
    }
    fn output(&self) -> &'static str {
        "primitives"
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "stq": cfg.stq })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let params = &ctx.config.stq;
        let (pc_path, traj_path) = (ctx.input(0), ctx.input(1));
        // Camera centre of each step (all views of a step share it).
        let cameras: BTreeMap<(String, u32), [f64; 3]> = read_step_context(traj_path)?
            .into_iter()
            .map(|s| {
                let t = s.views[0].1.translation;
                ((s.episode_id, s.step), [t.x, t.y, t.z])
            })
            .collect();
        let spec = dataset::spec("primitives")?;
        let mut writer = PartWriter::create(&ctx.output, spec, 1 << 20)?;
        let mut intervals = IntervalWriter::new(&writer)?;
        let mut progress = Progress::new(format!("stq {}/{}", ctx.shard, ctx.shards), cameras.len() as u64, "steps");
        let mut stats = BTreeMap::from([
            ("steps".to_string(), 0u64),
            ("searched".to_string(), 0),
            ("dense".to_string(), 0),
            ("peak".to_string(), 0),
        ]);

        let reader = open_part(pc_path, dataset::spec("point_cloud")?, 1 << 16)?;
        let mut acc = Accumulated::new(params);
        let mut current: Option<(String, u32)> = None;
        let mut row = 0usize;
        let finish_step = |key: &(String, u32),
                           acc: &mut Accumulated,
                           out: (&mut PartWriter, &mut IntervalWriter),
                           stats: &mut BTreeMap<String, u64>|
         -> Result<()> {
            let centre = cameras.get(key).ok_or_else(|| {
                anyhow!(
                    "{}: episode {} step {} has points but no camera in {}",
                    pc_path.display(),
                    key.0,
                    key.1,
                    traj_path.display()
                )
            })?;
            sample_step(key, centre, acc, out, stats)
        };
        for batch in reader {
            let batch = batch?;
            let ids = column::<StringArray>(&batch, "episode_id", pc_path)?;
            let steps = column::<UInt32Array>(&batch, "step", pc_path)?;
            let (x, y, z) = (
                column::<Float32Array>(&batch, "x", pc_path)?,
                column::<Float32Array>(&batch, "y", pc_path)?,
                column::<Float32Array>(&batch, "z", pc_path)?,
            );
            let (r, g, b) = (
                column::<UInt8Array>(&batch, "r", pc_path)?,
                column::<UInt8Array>(&batch, "g", pc_path)?,
                column::<UInt8Array>(&batch, "b", pc_path)?,
            );
            for i in 0..batch.num_rows() {
                let (id, step) = (ids.value(i), steps.value(i));
                if current.as_ref().is_none_or(|c| c.0 != id || c.1 != step) {
                    if let Some(c) = current.take() {
                        if (id, step) < (c.0.as_str(), c.1) {
                            bail!("{}: row {row}: rows are not sorted by (episode_id, step)", pc_path.display());
                        }
                        finish_step(&c, &mut acc, (&mut writer, &mut intervals), &mut stats)?;
                        progress.inc(1);
                        if c.0 != id {
                            acc = Accumulated::new(params);
                        }
                    }
                    current = Some((id.to_string(), step));
                }
                let p = [x.value(i), y.value(i), z.value(i)];
                if p.iter().any(|v| !v.is_finite()) {
                    bail!("{}: row {row}: point is not finite", pc_path.display());
                }
                acc.new.push(p);
                acc.rgb.push([r.value(i), g.value(i), b.value(i)]);
                acc.step.push(step);
                row += 1;
            }
        }
        if let Some(c) = current.take() {
            finish_step(&c, &mut acc, (&mut writer, &mut intervals), &mut stats)?;
            progress.inc(1);
        }
        intervals.finish(&mut writer)?;
        progress.finish();
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats, device: None })
    }
}

fn sample_step(
    key: &(String, u32),
    centre: &[f64; 3],
    acc: &mut Accumulated,
    (writer, intervals): (&mut PartWriter, &mut IntervalWriter),
    stats: &mut BTreeMap<String, u64>,
) -> Result<()> {
    let res = acc.sampler.step(&acc.new, *centre);
    acc.new.clear();
    let xyz = acc.sampler.points();
    *stats.get_mut("steps").expect("key") += 1;
    *stats.get_mut("searched").expect("key") += res.searched as u64;
    *stats.get_mut("dense").expect("key") += res.dense.iter().filter(|&&d| d).count() as u64;
    *stats.get_mut("peak").expect("key") += res.peak.iter().filter(|&&d| d).count() as u64;
    let values = primitive_values(&res, xyz, &acc.rgb, &acc.step);
    let points: Vec<u32> = res.keep.iter().map(|&i| i as u32).collect();
    intervals.step(writer, &key.0, key.1, &points, &values)
}

/// The value columns of `primitives` (after the interval keys) for a step's sample, from
/// B_t's positions, colours and source steps.
pub fn primitive_values(res: &StqResult, xyz: &[[f32; 3]], rgb: &[[u8; 3]], source_step: &[u32]) -> Vec<ArrayRef> {
    let idx = &res.keep;
    let f = |c: usize| -> ArrayRef { Arc::new(Float32Array::from_iter_values(idx.iter().map(|&i| xyz[i][c]))) };
    let u = |c: usize| -> ArrayRef { Arc::new(UInt8Array::from_iter_values(idx.iter().map(|&i| rgb[i][c]))) };
    vec![
        Arc::new(UInt32Array::from_iter_values(idx.iter().map(|&i| source_step[i]))),
        f(0),
        f(1),
        f(2),
        u(0),
        u(1),
        u(2),
        Arc::new(Float32Array::from(res.density.clone())),
        Arc::new(BooleanArray::from(res.dense.clone())),
        Arc::new(BooleanArray::from(res.peak.clone())),
    ]
}

/// The rows (step intervals) of a `primitives` part.
pub fn read_primitives(path: &Path) -> Result<Vec<RecordBatch>> {
    dataset::read_part(path, dataset::spec("primitives")?)
}
