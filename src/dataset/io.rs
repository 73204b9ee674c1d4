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
use super::temporary::Temporary;

/// What a finished part is.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PartInfo {
    pub rows: u64,
    pub bytes: u64,
    pub sha256: String,
}

/// Writes a file through a temporary sibling and a rename, so readers never see a partial
/// file. Stale temporaries of the same file (killed runs) are removed first; a terminating
/// signal removes this one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = Temporary::new(path);
    let mut f = File::create(tmp.path()).with_context(|| format!("creating {}", tmp.path().display()))?;
    f.write_all(bytes).with_context(|| format!("writing {}", tmp.path().display()))?;
    f.sync_all().with_context(|| format!("syncing {}", tmp.path().display()))?;
    drop(f);
    tmp.commit()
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

/// Bytes of encoded data a row group may buffer before it is flushed.
pub const MAX_ROW_GROUP_BYTES: usize = 32 << 20;

/// A Parquet part being written (to its [`Temporary`]: dropping an unfinished writer, on an
/// error on the way, leaves nothing behind).
pub struct PartWriter {
    writer: ArrowWriter<BufWriter<File>>,
    tmp: Temporary,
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
        Self::create_with(path, spec, sizes, &[], row_group_rows)
    }

    /// As [`PartWriter::create_sized`], also writing the optional columns of the settings in
    /// `optional` (see [`DatasetSpec::arrow_schema_with`]).
    pub fn create_with(
        path: &Path,
        spec: &DatasetSpec,
        sizes: &[(&str, i32)],
        optional: &[&str],
        row_group_rows: usize,
    ) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let schema = spec.arrow_schema_with(sizes, optional);
        if schema
            .fields()
            .iter()
            .any(|f| matches!(f.data_type(), arrow::datatypes::DataType::FixedSizeList(_, n) if *n < 0))
        {
            bail!("internal: {} needs the size of its \"any\"-sized columns", spec.dataset);
        }
        let tmp = Temporary::new(path);
        let file = File::create(tmp.path()).with_context(|| format!("creating {}", tmp.path().display()))?;
        // A fixed created_by and no timestamps: the same rows give the same bytes.
        let props = WriterProperties::builder()
            .set_created_by(format!("unitedvln {}", env!("CARGO_PKG_VERSION")))
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
            .set_max_row_group_row_count(Some(row_group_rows.max(1)))
            .build();
        let writer = ArrowWriter::try_new(BufWriter::new(file), schema.clone(), Some(props))?;
        Ok(PartWriter { writer, tmp, schema, rows: 0 })
    }

    pub fn schema(&self) -> Arc<Schema> {
        self.schema.clone()
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        if batch.schema().fields() != self.schema.fields() {
            bail!("internal: batch for {} does not have the dataset's schema", self.tmp.target().display());
        }
        self.rows += batch.num_rows() as u64;
        let w = &mut self.writer;
        w.write(batch).with_context(|| format!("writing {}", self.tmp.path().display()))?;
        // A row group is buffered in memory until it is flushed: cap it by bytes as well as
        // rows, so a writer's memory does not grow with the shard (wide rows such as CLIP
        // features would otherwise buffer hundreds of MB).
        if w.memory_size() >= MAX_ROW_GROUP_BYTES {
            w.flush().with_context(|| format!("writing {}", self.tmp.path().display()))?;
        }
        Ok(())
    }

    /// Ends the row group now (callers group rows by step so readers can stream them).
    pub fn flush(&mut self) -> Result<()> {
        self.writer.flush()?;
        Ok(())
    }

    /// Closes, syncs and renames into place.
    pub fn finish(self) -> Result<PartInfo> {
        let PartWriter { writer, tmp, rows, .. } = self;
        let at = tmp.path().display().to_string();
        let mut inner = writer.into_inner().with_context(|| format!("closing {at}"))?;
        inner.flush().with_context(|| format!("writing {at}"))?;
        let file = inner.into_inner().map_err(|e| anyhow!("flushing {at}: {}", e.error()))?;
        file.sync_all().with_context(|| format!("syncing {at}"))?;
        drop(file);
        let sha256 = sha256_file(tmp.path())?;
        let bytes = std::fs::metadata(tmp.path())?.len();
        let target = tmp.target().to_path_buf();
        tmp.commit()?;
        crate::pipeline::integrity::hashed(&target, &sha256);
        Ok(PartInfo { rows, bytes, sha256 })
    }
}

/// Opens a part after checking its schema against the spec; errors name the file.
pub fn open_part(path: &Path, spec: &DatasetSpec, batch_rows: usize) -> Result<PartReader> {
    open_part_columns(path, spec, batch_rows, None)
}

/// As [`open_part`], decoding only the named columns (the whole schema is still checked):
/// a stage that needs the ground truth of `renders` need not decode its renders.
pub fn open_part_columns(
    path: &Path,
    spec: &DatasetSpec,
    batch_rows: usize,
    columns: Option<&[&str]>,
) -> Result<PartReader> {
    let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a readable Parquet file", path.display()))?;
    spec.check(builder.schema(), &path.display().to_string())?;
    let total = builder.metadata().file_metadata().num_rows().max(0) as u64;
    if let Some(names) = columns {
        let roots: Vec<usize> = names
            .iter()
            .map(|n| builder.schema().index_of(n).map_err(|_| anyhow!("{}: missing column '{n}'", path.display())))
            .collect::<Result<_>>()?;
        let mask = parquet::arrow::ProjectionMask::roots(builder.parquet_schema(), roots);
        builder = builder.with_projection(mask);
    }
    let inner = builder.with_batch_size(batch_rows.max(1)).build()?;
    Ok(PartReader { inner, path: path.to_path_buf(), row: 0, total })
}

/// The record batches of a part; a failure while decoding (a damaged page, a codec) names
/// the file and the first row of the batch.
pub struct PartReader {
    inner: ParquetRecordBatchReader,
    path: PathBuf,
    row: u64,
    total: u64,
}

impl PartReader {
    /// Rows in the part (from its footer): the total a progress bar counts to.
    pub fn rows(&self) -> u64 {
        self.total
    }
}

impl Iterator for PartReader {
    type Item = Result<RecordBatch>;

    fn next(&mut self) -> Option<Result<RecordBatch>> {
        Some(match self.inner.next()? {
            Ok(b) => {
                self.row += b.num_rows() as u64;
                Ok(b)
            }
            Err(e) => Err(anyhow!("{}: reading rows from {}: {e}", self.path.display(), self.row)),
        })
    }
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
