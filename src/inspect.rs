//! `unitedvln inspect`: row counts, schema and sizes of a dataset's parts.

use std::fmt::Write as _;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::dataset::{self, schema::type_name};
use crate::pipeline::integrity::{plural, Completeness};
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

/// The dataset directories of an output root (those with a manifest), sorted by name.
pub fn dataset_dirs(root: &Path) -> Result<Vec<PathBuf>> {
    let mut subs: Vec<PathBuf> = std::fs::read_dir(root)
        .with_context(|| format!("reading {}", root.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir() && Manifest::path(p).exists())
        .collect();
    subs.sort();
    Ok(subs)
}

/// A report of one part file, one dataset directory, or every dataset under an output root.
pub fn inspect(path: &Path) -> Result<String> {
    if path.is_file() {
        return inspect_file(path);
    }
    if !path.is_dir() {
        bail!("{} is neither a file nor a directory", path.display());
    }
    let dir = path;
    let own = parts(dir)?;
    if own.is_empty() && !Manifest::path(dir).exists() {
        let subs = dataset_dirs(dir)?;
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

/// One Parquet file: its rows and schema check, and — when its directory has a manifest —
/// whether it is the file the manifest records (size and sha256).
fn inspect_file(path: &Path) -> Result<String> {
    let mut out = String::new();
    let dir = path.parent().unwrap_or(Path::new("."));
    let dataset = dataset_of(path).ok();
    let manifest = Manifest::read(dir).ok().flatten();
    writeln!(out, "file {} (dataset {})", path.display(), dataset.as_deref().unwrap_or("unknown"))?;
    let spec = dataset.as_deref().and_then(|d| dataset::spec(d).ok());
    let (line, schema_text, _, _) = part_line(path, spec, manifest.as_ref())?;
    writeln!(out, "  {:<32} {:>12} {:>10} {:>12}  {}", "part", "rows", "row groups", "bytes", "check")?;
    out.push_str(&line);
    let name = path.file_name().unwrap_or_default().to_string_lossy().to_string();
    if let Some(e) = manifest.as_ref().and_then(|m| m.parts.get(&name)) {
        match crate::pipeline::integrity::check_part(path, e, true) {
            None => writeln!(out, "  sha256 matches the manifest ({})", e.info.sha256)?,
            Some(problem) => writeln!(out, "  DAMAGED: {problem}")?,
        }
    }
    writeln!(out, "  schema:")?;
    out.push_str(&schema_text);
    Ok(out)
}

/// The dataset a part belongs to: its Parquet metadata, else its directory name.
pub fn dataset_of(f: &Path) -> Result<String> {
    let file = File::open(f).with_context(|| format!("opening {}", f.display()))?;
    let b = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("{}: not a readable Parquet file", f.display()))?;
    if let Some(n) = b.schema().metadata().get(dataset::schema::META_DATASET) {
        return Ok(n.clone());
    }
    let dir = f.parent().and_then(|p| p.file_name()).map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
    if dataset::spec(&dir).is_ok() {
        return Ok(dir);
    }
    bail!("{}: cannot tell which dataset it belongs to; pass --dataset", f.display())
}

/// The table line of one part and its schema (name, type per column).
fn part_line(
    p: &Path,
    spec: Option<&dataset::DatasetSpec>,
    manifest: Option<&Manifest>,
) -> Result<(String, String, u64, u64)> {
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
    let recorded = manifest.and_then(|m| m.parts.get(&p.file_name().unwrap_or_default().to_string_lossy().to_string()));
    let check = match recorded {
        Some(e) if e.info.bytes != size => format!("{check}; size differs from manifest ({} bytes)", e.info.bytes),
        Some(e) if manifest.is_some_and(|m| e.shards != m.shards) => {
            format!("{check}; recorded for {} shards", e.shards)
        }
        Some(_) => check,
        None if manifest.is_some() => format!("{check}; not in manifest"),
        None => check,
    };
    let line = format!(
        "  {:<32} {:>12} {:>10} {:>12}  {}\n",
        p.file_name().unwrap_or_default().to_string_lossy(),
        n,
        md.num_row_groups(),
        size,
        check
    );
    let mut schema_text = String::new();
    for f in b.schema().fields() {
        writeln!(
            schema_text,
            "    {:<20} {}{}",
            f.name(),
            type_name(f.data_type()),
            if f.is_nullable() { " (nullable)" } else { "" }
        )?;
    }
    Ok((line, schema_text, n, size))
}

fn inspect_dataset(dir: &Path) -> Result<String> {
    let mut out = String::new();
    let name = dir.file_name().unwrap_or_default().to_string_lossy().to_string();
    let manifest = Manifest::read(dir)?;
    writeln!(out, "dataset {name} ({})", dir.display())?;
    if let Some(m) = &manifest {
        writeln!(
            out,
            "  stage {}, schema v{}, tool {}, {} shard{}, {} part{} recorded",
            m.stage,
            m.schema_version,
            m.tool_version,
            m.shards,
            if m.shards == 1 { "" } else { "s" },
            m.parts.len(),
            if m.parts.len() == 1 { "" } else { "s" }
        )?;
        writeln!(out, "  parts: {}", Completeness::of(dir, m)?.describe())?;
    } else {
        writeln!(out, "  no {} (not written by unitedvln, or not finished)", crate::pipeline::manifest::MANIFEST)?;
    }
    let temporaries = crate::dataset::temporary::list(dir);
    if !temporaries.is_empty() {
        let stale = temporaries.iter().filter(|(_, why)| why.is_some()).count();
        writeln!(
            out,
            "  temporaries: {} ({stale} stale, removed by the next run that writes their part; {} being written by a running process)",
            temporaries.len(),
            temporaries.len() - stale
        )?;
    }
    let spec = dataset::spec(&name).ok();
    let (mut rows, mut bytes) = (0u64, 0u64);
    let parts = parts(dir)?;
    let mut schema_text = String::new();
    writeln!(out, "  {:<32} {:>12} {:>10} {:>12}  {}", "part", "rows", "row groups", "bytes", "check")?;
    for p in &parts {
        let (line, schema, n, size) = part_line(p, spec, manifest.as_ref())?;
        out.push_str(&line);
        rows += n;
        bytes += size;
        if schema_text.is_empty() {
            schema_text = schema;
        }
    }
    writeln!(
        out,
        "  total: {} part{}, {rows} row{}, {:.2} MiB",
        parts.len(),
        plural(parts.len() as u64),
        plural(rows),
        bytes as f64 / (1 << 20) as f64
    )?;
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
