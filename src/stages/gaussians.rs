//! `gaussians` stage (`primitives` → `gaussians`): one image Gaussian per primitive, its
//! rotation, scale and opacity from the configured initialiser. The initialiser runs on
//! each step's whole P′_t (the analytic scale depends on a primitive's nearest neighbours
//! in P′_t); the output is stored as step intervals, so a Gaussian whose parameters do not
//! change from one step to the next is stored once.

use std::sync::Arc;

use anyhow::Result;
use arrow::array::{ArrayRef, Float32Array, UInt32Array, UInt8Array};

use crate::dataset::arrays::{fixed_size_list, spec_type};
use crate::dataset::intervals::{for_each_step, IntervalWriter};
use crate::dataset::{self, column, DatasetSpec, PartWriter};
use crate::gaussians::{GaussianInitialiser, GaussianParams};
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;

pub struct GaussiansStage;

impl Stage for GaussiansStage {
    fn name(&self) -> StageName {
        StageName::Gaussians
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["primitives"]
    }
    fn output(&self) -> &'static str {
        "gaussians"
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        // The analytic settings only: learned Gaussians are regressed by `render`, so this
        // dataset (and its configuration hash) does not depend on the weights.
        let a = cfg.gaussians.analytic();
        serde_json::json!({ "gaussians": a, "initialiser": a.describe() })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let init = &ctx.config.gaussians.analytic();
        let input = ctx.input(0);
        let spec = dataset::spec("gaussians")?;
        let mut writer = PartWriter::create(&ctx.output, spec, 1 << 20)?;
        let mut intervals = IntervalWriter::new(&writer)?;
        // The step count the stq stage recorded for this part: the progress total.
        let total = crate::pipeline::manifest::Manifest::read(&ctx.root.join("primitives"))
            .ok()
            .flatten()
            .and_then(|m| m.part(ctx.shard, ctx.shards).and_then(|e| e.stats.get("steps").copied()))
            .unwrap_or(0);
        let mut progress = Progress::new(format!("gaussians {}/{}", ctx.shard, ctx.shards), total, "steps");
        let mut steps = 0u64;
        for_each_step(input, "primitives", |id, step, batch| {
            let (x, y, z) = (
                column::<Float32Array>(batch, "x", input)?,
                column::<Float32Array>(batch, "y", input)?,
                column::<Float32Array>(batch, "z", input)?,
            );
            let (r, g, b) = (
                column::<UInt8Array>(batch, "r", input)?,
                column::<UInt8Array>(batch, "g", input)?,
                column::<UInt8Array>(batch, "b", input)?,
            );
            let n = batch.num_rows();
            let ids = column::<UInt32Array>(batch, "point", input)?.values().to_vec();
            let points: Vec<[f32; 3]> = (0..n).map(|i| [x.value(i), y.value(i), z.value(i)]).collect();
            let colours: Vec<[u8; 3]> = (0..n).map(|i| [r.value(i), g.value(i), b.value(i)]).collect();
            let p = init.initialise(&points, &colours);
            let values = gaussian_values(spec, &points, &colours, p)?;
            intervals.step(&mut writer, id, step, &ids, &values)?;
            steps += 1;
            progress.inc(1);
            Ok(())
        })?;
        intervals.finish(&mut writer)?;
        progress.finish();
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats: [("steps".to_string(), steps)].into(), device: None })
    }
}

/// The value columns of `gaussians` (after the interval keys): one Gaussian per primitive.
pub fn gaussian_values(
    spec: &DatasetSpec,
    points: &[[f32; 3]],
    colours: &[[u8; 3]],
    p: GaussianParams,
) -> Result<Vec<ArrayRef>> {
    let n = points.len();
    let flat3 = |v: &dyn Fn(usize) -> [f32; 3]| -> Vec<f32> { (0..n).flat_map(v).collect() };
    Ok(vec![
        fixed_size_list(spec_type(spec, "mean"), Arc::new(Float32Array::from(flat3(&|i| points[i]))))?,
        fixed_size_list(
            spec_type(spec, "quat"),
            Arc::new(Float32Array::from(p.quats.iter().flatten().copied().collect::<Vec<_>>())),
        )?,
        fixed_size_list(
            spec_type(spec, "scale"),
            Arc::new(Float32Array::from(p.scales.iter().flatten().copied().collect::<Vec<_>>())),
        )?,
        Arc::new(Float32Array::from(p.opacities)),
        fixed_size_list(
            spec_type(spec, "rgb"),
            Arc::new(Float32Array::from(flat3(&|i| colours[i].map(|c| c as f32 / 255.0)))),
        )?,
    ])
}
