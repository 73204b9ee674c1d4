//! `unitedvln inspect`: row counts, schema and sizes of a dataset's parts.

use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::dataset::{self, schema::type_name};
use crate::pipeline::manifest::Manifest;

/// The Parquet parts of a dataset directory, sorted by name.
pub fn parts(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "parquet")
                && !p.file_name().unwrap_or_default().to_string_lossy().starts_with('.')
        })
        .collect();
    out.sort();
    Ok(out)
}

/// A report of one dataset directory, or of every dataset under an output root.
pub fn inspect(dir: &Path) -> Result<String> {
    if !dir.is_dir() {
        bail!("{} is not a directory", dir.display());
    }
    let own = parts(dir)?;
    if own.is_empty() {
        let mut subs: Vec<PathBuf> = std::fs::read_dir(dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir() && Manifest::path(p).exists())
            .collect();
        subs.sort();
        if subs.is_empty() {
            bail!("{} has no Parquet parts and no dataset directories", dir.display());
        }
        let mut out = String::new();
        for s in subs {
            out.push_str(&inspect_dataset(&s)?);
            out.push('\n');
        }
        return Ok(out);
    }
    inspect_dataset(dir)
}

fn inspect_dataset(dir: &Path) -> Result<String> {
    let mut out = String::new();
    let name = dir.file_name().unwrap_or_default().to_string_lossy().to_string();
    let manifest = Manifest::read(dir)?;
    writeln!(out, "dataset {name} ({})", dir.display())?;
    if let Some(m) = &manifest {
        writeln!(
            out,
            "  stage {}, schema v{}, tool {}, {} shards, {} parts recorded",
            m.stage,
            m.schema_version,
            m.tool_version,
            m.shards,
            m.parts.len()
        )?;
    } else {
        writeln!(out, "  no {} (not written by unitedvln, or not finished)", crate::pipeline::manifest::MANIFEST)?;
    }
    let spec = dataset::spec(&name).ok();
    let (mut rows, mut bytes) = (0u64, 0u64);
    let parts = parts(dir)?;
    let mut schema_text = String::new();
    writeln!(out, "  {:<32} {:>12} {:>10} {:>12}  {}", "part", "rows", "row groups", "bytes", "check")?;
    for p in &parts {
        let f = File::open(p).with_context(|| format!("opening {}", p.display()))?;
        let b = ParquetRecordBatchReaderBuilder::try_new(f)
            .with_context(|| format!("{}: not a readable Parquet file", p.display()))?;
        let md = b.metadata();
        let n = md.file_metadata().num_rows() as u64;
        let size = std::fs::metadata(p)?.len();
        let check = match spec {
            Some(s) => match s.check(b.schema(), &p.display().to_string()) {
                Ok(()) => format!("schema v{} ok", s.version),
                Err(e) => format!("SCHEMA MISMATCH: {e}"),
            },
            None => "no schema for this name".to_string(),
        };
        let recorded =
            manifest.as_ref().and_then(|m| m.parts.get(&p.file_name().unwrap().to_string_lossy().to_string()));
        let check = match recorded {
            Some(e) if e.info.bytes != size => format!("{check}; size differs from manifest ({} bytes)", e.info.bytes),
            Some(_) => check,
            None if manifest.is_some() => format!("{check}; not in manifest"),
            None => check,
        };
        writeln!(
            out,
            "  {:<32} {:>12} {:>10} {:>12}  {}",
            p.file_name().unwrap().to_string_lossy(),
            n,
            md.num_row_groups(),
            size,
            check
        )?;
        rows += n;
        bytes += size;
        if schema_text.is_empty() {
            for f in b.schema().fields() {
                writeln!(
                    schema_text,
                    "    {:<20} {}{}",
                    f.name(),
                    type_name(f.data_type()),
                    if f.is_nullable() { " (nullable)" } else { "" }
                )?;
            }
        }
    }
    writeln!(out, "  total: {} parts, {rows} rows, {:.2} MiB", parts.len(), bytes as f64 / (1 << 20) as f64)?;
    if let Some(m) = &manifest {
        let mut stats = std::collections::BTreeMap::<String, u64>::new();
        for e in m.parts.values() {
            for (k, v) in &e.stats {
                *stats.entry(k.clone()).or_default() += v;
            }
        }
        if !stats.is_empty() {
            let s: Vec<String> = stats.iter().map(|(k, v)| format!("{k} = {v}")).collect();
            writeln!(out, "  stats: {}", s.join(", "))?;
        }
    }
    if !schema_text.is_empty() {
        writeln!(out, "  schema:")?;
        out.push_str(&schema_text);
    }
    Ok(out)
}
