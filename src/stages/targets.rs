//! `targets` stage (`renders` → `clip_targets`): the CLIP embedding of the ground truth of
//! every rendered view, the target of the pre-training feature loss.

use std::sync::Arc;

use anyhow::Result;
use arrow::array::{Array, ArrayRef, Float32Array, ListArray, RecordBatch, UInt32Array, UInt8Array};

use crate::dataset::arrays::{fixed_size_list, list, spec_type};
use crate::dataset::{self, column, open_part_columns, PartWriter};
use crate::encoder::clip::l2_normalise;
use crate::encoder::preprocess::clip_preprocess;
use crate::pipeline::{PipelineConfig, ShardContext, ShardOutput, Stage, StageName};
use crate::progress::Progress;

pub struct TargetsStage;

impl Stage for TargetsStage {
    fn name(&self) -> StageName {
        StageName::Targets
    }
    fn inputs(&self, _cfg: &PipelineConfig) -> &'static [&'static str] {
        &["renders"]
    }
    fn output(&self) -> &'static str {
        "clip_targets"
    }
    fn preflight(&self, cfg: &PipelineConfig) -> Result<()> {
        cfg.encoder.preflight()
    }
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value {
        cfg.encoder.manifest_config()
    }

    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput> {
        let set = &ctx.config.encoder;
        let enc = set.load("targets")?;
        let input = ctx.input(0);
        let size = set.model.projection;
        let spec = dataset::spec("clip_targets")?;
        let mut writer = PartWriter::create_sized(&ctx.output, spec, &[("embedding", size as i32)], 1 << 14)?;
        // Only the ground truth and the keys: the renders themselves are most of the bytes.
        let wanted = ["episode_id", "step", "target", "kind", "candidate", "view", "width", "height", "gt_rgb"];
        let reader = open_part_columns(input, dataset::spec("renders")?, set.batch_views.max(1), Some(&wanted))?;
        let mut progress = Progress::new(format!("targets {}/{}", ctx.shard, ctx.shards), reader.rows(), "views");
        let mut row = 0usize;
        for batch in reader {
            let batch = batch?;
            let (w, h) =
                (column::<UInt32Array>(&batch, "width", input)?, column::<UInt32Array>(&batch, "height", input)?);
            let gt = column::<ListArray>(&batch, "gt_rgb", input)?;
            let n = batch.num_rows();
            let mut pixels = Vec::new();
            for r in 0..n {
                let (ww, hh) = (w.value(r) as usize, h.value(r) as usize);
                let img = gt.value(r);
                let img = img.as_any().downcast_ref::<UInt8Array>().expect("schema checked");
                if img.len() != ww * hh * 3 {
                    anyhow::bail!(
                        "{}: row {}: gt_rgb has {} values, width x height x 3 = {}",
                        input.display(),
                        row + r,
                        img.len(),
                        ww * hh * 3
                    );
                }
                pixels.extend(clip_preprocess(img.values(), ww, hh, set.model.image));
            }
            let out = enc.forward(&enc.batch(pixels, n)?)?;
            let emb: Vec<f32> = l2_normalise(&out.image_embeds)?.flatten_all()?.to_vec1()?;
            let grid: Option<Vec<f32>> = if set.target_patch_grid {
                Some(enc.patch_grid(&out, set.patch_features)?.flatten_all()?.to_vec1()?)
            } else {
                None
            };
            let keep = |name: &str| -> Result<ArrayRef> {
                Ok(batch
                    .column_by_name(name)
                    .ok_or_else(|| anyhow::anyhow!("{}: missing column '{name}'", input.display()))?
                    .clone())
            };
            let schema = writer.schema();
            let embedding =
                fixed_size_list(schema.field_with_name("embedding")?.data_type(), Arc::new(Float32Array::from(emb)))?;
            let grid_col: ArrayRef = match grid {
                Some(g) => {
                    let per = g.len() / n.max(1);
                    list(spec_type(spec, "patch_grid"), &vec![per; n], Arc::new(Float32Array::from(g)))?
                }
                None => arrow::array::new_null_array(spec_type(spec, "patch_grid"), n),
            };
            let columns: Vec<ArrayRef> = vec![
                keep("episode_id")?,
                keep("step")?,
                keep("target")?,
                keep("kind")?,
                keep("candidate")?,
                keep("view")?,
                embedding,
                grid_col,
            ];
            writer.write(&RecordBatch::try_new(writer.schema(), columns)?)?;
            row += n;
            progress.inc(n as u64);
        }
        progress.finish();
        let info = writer.finish()?;
        Ok(ShardOutput { info, stats: [("views".to_string(), row as u64)].into(), device: Some(enc.describe_device()) })
    }
}
