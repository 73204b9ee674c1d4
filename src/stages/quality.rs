//! `quality` stage (`renders` → `quality`): PSNR, SSIM, L1, depth error and coverage of
//! every rendered view against its ground truth.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use arrow::array::{Array, ArrayRef, Float32Array, ListArray, PrimitiveArray, RecordBatch, UInt32Array};
use arrow::datatypes::{ArrowPrimitiveType, Float32Type, UInt8Type};
use rayon::prelude::*;

use crate::dataset::{self, column, open_part, PartWriter};
use crate::metrics;
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;

pub struct QualityStage;

/// Metrics of one rendered view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewQuality {
    pub psnr: f64,
    pub ssim: f64,
    pub l1: f64,
    pub depth_mae: Option<f64>,
    pub coverage: f64,
    /// Median of the valid ground-truth depths (the lower middle value for an even count).
    pub gt_depth_median: Option<f64>,
}

/// Scores a render (float colour, alpha, depth) against u8 ground truth and its depth.
pub fn score(
    rgb: &[f32],
    alpha: &[f32],
    depth: &[f32],
    gt_rgb: &[u8],
    gt_depth: &[f32],
    width: usize,
    height: usize,
) -> ViewQuality {
    let gt: Vec<f32> = gt_rgb.iter().map(|&v| v as f32 / 255.0).collect();
    let (mut err, mut n) = (0.0f64, 0usize);
    for p in 0..alpha.len() {
        if alpha[p] > 0.5 && gt_depth[p] > 0.0 && gt_depth[p].is_finite() {
            err += (depth[p] - gt_depth[p]).abs() as f64;
            n += 1;
        }
    }
    ViewQuality {
        psnr: metrics::psnr(rgb, &gt),
        ssim: metrics::ssim(rgb, &gt, width, height, 3),
        l1: metrics::l1(rgb, &gt),
        depth_mae: (n > 0).then(|| err / n as f64),
        coverage: metrics::coverage(alpha),
        gt_depth_median: median_valid_depth(gt_depth),
    }
}

/// The median of the depths that are measurements (finite, > 0); None if there are none.
pub fn median_valid_depth(depth: &[f32]) -> Option<f64> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let mid = (v.len() - 1) / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    Some(*m as f64)
}

/// Row `r` of a list column of primitive `T`, checked against its expected length.
pub(crate) fn list_row<T: ArrowPrimitiveType>(
    l: &ListArray,
    r: usize,
    name: &str,
    file: &Path,
    row: usize,
    want: usize,
) -> Result<Vec<T::Native>> {
    let v = l.value(r);
    let a = v.as_any().downcast_ref::<PrimitiveArray<T>>().expect("schema checked");
    if a.len() != want {
        bail!("{}: row {row}: column '{name}' has {} values, width x height says {want}", file.display(), a.len());
    }
    Ok(a.values().to_vec())
}

impl Stage for QualityStage {
    fn name(&self) -> StageName {
        StageName::Quality
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["renders"]
    }
    fn output(&self) -> &'static str {
        "quality"
    }
    fn config(&self, _cfg: &PipelineConfig) -> serde_json::Value {
        serde_json::json!({ "ssim": "gaussian 11, sigma 1.5, zero padding", "psnr_peak": 1.0 })
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let input = ctx.input(0);
        let spec = dataset::spec("quality")?;
        let mut writer = PartWriter::create(&ctx.output, spec, 1 << 16)?;
        // A rendered view is about 1.2 MB at 224²: a few at a time keeps memory flat.
        let reader = open_part(input, dataset::spec("renders")?, 8)?;
        let mut progress = Progress::new(format!("quality {}/{}", ctx.shard, ctx.shards), reader.rows(), "views");
        let mut row = 0usize;
        for batch in reader {
            let batch = batch?;
            let (w, h) =
                (column::<UInt32Array>(&batch, "width", input)?, column::<UInt32Array>(&batch, "height", input)?);
            let (rgb, alpha, depth) = (
                column::<ListArray>(&batch, "rgb", input)?,
                column::<ListArray>(&batch, "alpha", input)?,
                column::<ListArray>(&batch, "depth", input)?,
            );
            let (gt_rgb, gt_depth) =
                (column::<ListArray>(&batch, "gt_rgb", input)?, column::<ListArray>(&batch, "gt_depth", input)?);
            let scores: Vec<Result<ViewQuality>> = (0..batch.num_rows())
                .into_par_iter()
                .map(|r| {
                    let (ww, hh) = (w.value(r) as usize, h.value(r) as usize);
                    let at = row + r;
                    let c = list_row::<Float32Type>(rgb, r, "rgb", input, at, ww * hh * 3)?;
                    let a = list_row::<Float32Type>(alpha, r, "alpha", input, at, ww * hh)?;
                    let d = list_row::<Float32Type>(depth, r, "depth", input, at, ww * hh)?;
                    let g = list_row::<UInt8Type>(gt_rgb, r, "gt_rgb", input, at, ww * hh * 3)?;
                    let gd = list_row::<Float32Type>(gt_depth, r, "gt_depth", input, at, ww * hh)?;
                    Ok(score(&c, &a, &d, &g, &gd, ww, hh))
                })
                .collect();
            let scores: Vec<ViewQuality> = scores.into_iter().collect::<Result<_>>()?;
            let keep = |name: &str| -> Result<ArrayRef> {
                Ok(batch
                    .column_by_name(name)
                    .ok_or_else(|| anyhow::anyhow!("{}: missing column '{name}'", input.display()))?
                    .clone())
            };
            let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
            let columns: Vec<ArrayRef> = vec![
                keep("episode_id")?,
                keep("scene_id")?,
                keep("split")?,
                keep("step")?,
                keep("target")?,
                keep("kind")?,
                keep("candidate")?,
                keep("view")?,
                f(scores.iter().map(|s| s.psnr as f32).collect()),
                f(scores.iter().map(|s| s.ssim as f32).collect()),
                f(scores.iter().map(|s| s.l1 as f32).collect()),
                Arc::new(Float32Array::from(scores.iter().map(|s| s.depth_mae.map(|v| v as f32)).collect::<Vec<_>>())),
                f(scores.iter().map(|s| s.coverage as f32).collect()),
                Arc::new(Float32Array::from(
                    scores.iter().map(|s| s.gt_depth_median.map(|v| v as f32)).collect::<Vec<_>>(),
                )),
                keep("n_gaussians")?,
                keep("render_ms")?,
                keep("nearest_visited")?,
            ];
            writer.write(&RecordBatch::try_new(writer.schema(), columns)?)?;
            row += batch.num_rows();
            progress.inc(batch.num_rows() as u64);
        }
        progress.finish();
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats: [("views".to_string(), row as u64)].into(), device: None })
    }
}
