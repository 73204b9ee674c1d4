//! Parquet parts: atomic, schema-checked, byte-reproducible writes, and checked reads.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};
use arrow::array::{Array, RecordBatch};
use arrow::datatypes::Schema;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use sha2::{Digest, Sha256};

use super::schema::DatasetSpec;

/// What a finished part is.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PartInfo {
    pub rows: u64,
    pub bytes: u64,
    pub sha256: String,
}

/// Writes a file through a temporary sibling and a rename, so readers never see a partial
/// file and a killed run leaves only a `.tmp` that the next run overwrites.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_path(path);
    {
        let mut f = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        f.write_all(bytes).with_context(|| format!("writing {}", tmp.display()))?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// `.NAME.<pid>.tmp` beside the target: the leading dot keeps pyarrow, polars globs and
/// duckdb globs over `*.parquet` from ever picking it up.
fn tmp_path(path: &Path) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex::encode(h.finalize()))
}

/// A Parquet part being written.
pub struct PartWriter {
    path: PathBuf,
    tmp: PathBuf,
    writer: Option<ArrowWriter<BufWriter<File>>>,
    schema: Arc<Schema>,
    rows: u64,
}

impl PartWriter {
    /// `row_group_rows` bounds memory while writing and sets the unit of parallel reads.
    pub fn create(path: &Path, spec: &DatasetSpec, row_group_rows: usize) -> Result<Self> {
        Self::create_sized(path, spec, &[], row_group_rows)
    }

    /// As [`PartWriter::create`], with the sizes of the spec's `"size": "any"` columns.
    pub fn create_sized(path: &Path, spec: &DatasetSpec, sizes: &[(&str, i32)], row_group_rows: usize) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let tmp = tmp_path(path);
        let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let schema = spec.arrow_schema_sized(sizes);
        if schema
            .fields()
            .iter()
            .any(|f| matches!(f.data_type(), arrow::datatypes::DataType::FixedSizeList(_, n) if *n < 0))
        {
            bail!("internal: {} needs the size of its \"any\"-sized columns", spec.dataset);
        }
        // A fixed created_by and no timestamps: the same rows give the same bytes.
        let props = WriterProperties::builder()
            .set_created_by(format!("unitedvln {}", env!("CARGO_PKG_VERSION")))
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
            .set_max_row_group_row_count(Some(row_group_rows.max(1)))
            .build();
        let writer = ArrowWriter::try_new(BufWriter::new(file), schema.clone(), Some(props))?;
        Ok(PartWriter { path: path.to_path_buf(), tmp, writer: Some(writer), schema, rows: 0 })
    }

    pub fn schema(&self) -> Arc<Schema> {
        self.schema.clone()
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        if batch.schema().fields() != self.schema.fields() {
            bail!("internal: batch for {} does not have the dataset's schema", self.path.display());
        }
        self.rows += batch.num_rows() as u64;
        self.writer
            .as_mut()
            .expect("writer open")
            .write(batch)
            .with_context(|| format!("writing {}", self.tmp.display()))
    }

    /// Ends the row group now (callers group rows by step so readers can stream them).
    pub fn flush(&mut self) -> Result<()> {
        self.writer.as_mut().expect("writer open").flush()?;
        Ok(())
    }

    /// Closes, syncs and renames into place.
    pub fn finish(mut self) -> Result<PartInfo> {
        let writer = self.writer.take().expect("writer open");
        let mut inner = writer.into_inner().with_context(|| format!("closing {}", self.tmp.display()))?;
        inner.flush()?;
        let file = inner.into_inner().map_err(|e| anyhow!("flushing {}: {}", self.tmp.display(), e.error()))?;
        file.sync_all()?;
        drop(file);
        let sha256 = sha256_file(&self.tmp)?;
        let bytes = std::fs::metadata(&self.tmp)?.len();
        std::fs::rename(&self.tmp, &self.path)
            .with_context(|| format!("renaming {} to {}", self.tmp.display(), self.path.display()))?;
        Ok(PartInfo { rows: self.rows, bytes, sha256 })
    }
}

impl Drop for PartWriter {
    fn drop(&mut self) {
        if self.writer.is_some() {
            // Not finished (an error on the way): leave nothing behind.
            self.writer.take();
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Opens a part after checking its schema against the spec; errors name the file.
pub fn open_part(path: &Path, spec: &DatasetSpec, batch_rows: usize) -> Result<ParquetRecordBatchReader> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a readable Parquet file", path.display()))?;
    spec.check(builder.schema(), &path.display().to_string())?;
    Ok(builder.with_batch_size(batch_rows.max(1)).build()?)
}

/// Checks a part's schema without reading its rows.
pub fn validate_part(path: &Path, spec: &DatasetSpec) -> Result<()> {
    open_part(path, spec, 1).map(|_| ())
}

/// Reads a whole part (small datasets only: episodes, manifests of tests).
pub fn read_part(path: &Path, spec: &DatasetSpec) -> Result<Vec<RecordBatch>> {
    let reader = open_part(path, spec, 8192)?;
    reader.map(|b| b.with_context(|| format!("reading {}", path.display()))).collect()
}

/// A typed column of a batch; errors name the column and the file.
pub fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, file: &Path) -> Result<&'a T> {
    batch
        .column_by_name(name)
        .ok_or_else(|| anyhow!("{}: missing column '{name}'", file.display()))?
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| anyhow!("{}: column '{name}' has an unexpected type", file.display()))
}

/// Errors on nulls in a column the schema says is not nullable (Parquet readers may still
/// produce them from foreign files).
pub fn no_nulls(array: &dyn Array, name: &str, file: &Path) -> Result<()> {
    if array.null_count() > 0 {
        let row = (0..array.len()).find(|&i| array.is_null(i)).unwrap_or(0);
        bail!("{}: row {row}: column '{name}' is null", file.display());
    }
    Ok(())
}
