//! The training log: one Parquet row per optimiser step, and one per validation, each file
//! rewritten atomically at every checkpoint (small: a row is a few numbers).

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use arrow::array::{ArrayRef, Float64Array, UInt64Array};
use arrow::datatypes::{Field, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use crate::dataset::io::write_atomic;

/// One optimiser step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    pub step: u64,
    pub loss: f64,
    pub l1: f64,
    pub l2: f64,
    pub ssim: f64,
    /// Mean PSNR of the batch's rendered views (dB).
    pub psnr: f64,
    /// Mean L2^f of the batch (0 without the feature loss).
    pub feature: f64,
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Training wall time up to the end of this step, over all resumptions (seconds).
    pub wall_s: f64,
}

/// One validation on the held-out views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationRow {
    pub step: u64,
    pub views: u64,
    /// Mean PSNR / SSIM of the learned Gaussians' renders (crate::metrics).
    pub psnr: f64,
    pub ssim: f64,
    /// The same views rendered from the analytic initialiser's Gaussians.
    pub analytic_psnr: f64,
    pub analytic_ssim: f64,
}

fn write(path: &Path, columns: Vec<(&str, ArrayRef)>) -> Result<()> {
    let fields: Vec<Field> =
        columns.iter().map(|(n, a)| Field::new(n.to_string(), a.data_type().clone(), false)).collect();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|(_, a)| a).collect())?;
    let props = WriterProperties::builder().set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?)).build();
    let mut bytes = Vec::new();
    let mut w = ArrowWriter::try_new(&mut bytes, schema, Some(props))?;
    w.write(&batch)?;
    w.close()?;
    write_atomic(path, &bytes)
}

fn f64s<T>(rows: &[T], f: impl Fn(&T) -> f64) -> ArrayRef {
    Arc::new(Float64Array::from(rows.iter().map(f).collect::<Vec<_>>()))
}

fn u64s<T>(rows: &[T], f: impl Fn(&T) -> u64) -> ArrayRef {
    Arc::new(UInt64Array::from(rows.iter().map(f).collect::<Vec<_>>()))
}

pub fn write_steps(path: &Path, rows: &[StepRow]) -> Result<()> {
    write(
        path,
        vec![
            ("step", u64s(rows, |r| r.step)),
            ("loss", f64s(rows, |r| r.loss)),
            ("l1", f64s(rows, |r| r.l1)),
            ("l2", f64s(rows, |r| r.l2)),
            ("ssim", f64s(rows, |r| r.ssim)),
            ("psnr", f64s(rows, |r| r.psnr)),
            ("feature", f64s(rows, |r| r.feature)),
            ("lr", f64s(rows, |r| r.lr)),
            ("grad_norm", f64s(rows, |r| r.grad_norm)),
            ("wall_s", f64s(rows, |r| r.wall_s)),
        ],
    )
}

pub fn write_validations(path: &Path, rows: &[ValidationRow]) -> Result<()> {
    write(
        path,
        vec![
            ("step", u64s(rows, |r| r.step)),
            ("views", u64s(rows, |r| r.views)),
            ("psnr", f64s(rows, |r| r.psnr)),
            ("ssim", f64s(rows, |r| r.ssim)),
            ("analytic_psnr", f64s(rows, |r| r.analytic_psnr)),
            ("analytic_ssim", f64s(rows, |r| r.analytic_ssim)),
        ],
    )
}

/// The columns of a log file: the u64 ones and the f64 ones, by name.
type Columns = (std::collections::BTreeMap<String, Vec<u64>>, std::collections::BTreeMap<String, Vec<f64>>);

fn read_columns(path: &Path) -> Result<Columns> {
    use anyhow::Context;
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a Parquet file", path.display()))?
        .build()?;
    let (mut ints, mut floats) = Columns::default();
    for batch in reader {
        let batch = batch?;
        for (field, col) in batch.schema().fields().iter().zip(batch.columns()) {
            if let Some(a) = col.as_any().downcast_ref::<UInt64Array>() {
                ints.entry(field.name().clone()).or_default().extend(a.values().iter());
            } else if let Some(a) = col.as_any().downcast_ref::<Float64Array>() {
                floats.entry(field.name().clone()).or_default().extend(a.values().iter());
            }
        }
    }
    Ok((ints, floats))
}

fn take<T: Clone>(path: &Path, m: &std::collections::BTreeMap<String, Vec<T>>, name: &str) -> Result<Vec<T>> {
    m.get(name).cloned().ok_or_else(|| anyhow::anyhow!("{}: no column {name} of the expected type", path.display()))
}

/// Reads a step log back (a resumed run continues it).
pub fn read_steps(path: &Path) -> Result<Vec<StepRow>> {
    let (ints, floats) = read_columns(path)?;
    let step = take(path, &ints, "step")?;
    let f = |n: &str| take(path, &floats, n);
    let (loss, l1, l2, ssim, psnr, lr, gn, wall) =
        (f("loss")?, f("l1")?, f("l2")?, f("ssim")?, f("psnr")?, f("lr")?, f("grad_norm")?, f("wall_s")?);
    // Logs of runs before the feature loss have no such column.
    let feature = f("feature").unwrap_or_else(|_| vec![0.0; step.len()]);
    Ok((0..step.len())
        .map(|i| StepRow {
            step: step[i],
            loss: loss[i],
            l1: l1[i],
            l2: l2[i],
            ssim: ssim[i],
            psnr: psnr[i],
            feature: feature[i],
            lr: lr[i],
            grad_norm: gn[i],
            wall_s: wall[i],
        })
        .collect())
}

/// Reads a validation log back.
pub fn read_validations(path: &Path) -> Result<Vec<ValidationRow>> {
    let (ints, floats) = read_columns(path)?;
    let (step, views) = (take(path, &ints, "step")?, take(path, &ints, "views")?);
    let f = |n: &str| take(path, &floats, n);
    let (psnr, ssim, ap, as_) = (f("psnr")?, f("ssim")?, f("analytic_psnr")?, f("analytic_ssim")?);
    Ok((0..step.len())
        .map(|i| ValidationRow {
            step: step[i],
            views: views[i],
            psnr: psnr[i],
            ssim: ssim[i],
            analytic_psnr: ap[i],
            analytic_ssim: as_[i],
        })
        .collect())
}
