//! The dataset card (`README.md` of a release): what is inside, row counts, the render
//! quality summary, how to load it, how to check it. `verify` reads its counts table back
//! and compares it with the parts.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use anyhow::Result;
use polars::prelude::*;

use super::manifest::{ReleaseManifest, CARD, CHECKSUMS, PIPELINE_FILE, RELEASE_MANIFEST};
use crate::dataset;

/// Quality over every rendered view of the release's `quality` dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct QualitySummary {
    pub views: u64,
    pub psnr_mean: f64,
    pub psnr_median: f64,
    pub ssim_mean: f64,
    pub l1_mean: f64,
    pub coverage_mean: f64,
}

impl QualitySummary {
    /// Over the given parts of a `quality` dataset (polars, as `unitedvln report` does).
    pub fn of(parts: &[std::path::PathBuf]) -> Result<QualitySummary> {
        let paths: Vec<PlRefPath> = parts.iter().map(|p| PlRefPath::from(p.display().to_string().as_str())).collect();
        let lf = LazyFrame::scan_parquet_files(paths.into(), ScanArgsParquet { glob: false, ..Default::default() })?;
        let df = lf
            .select([
                len().cast(DataType::UInt64).alias("views"),
                col("psnr").cast(DataType::Float64).mean().alias("psnr_mean"),
                col("psnr").cast(DataType::Float64).median().alias("psnr_median"),
                col("ssim").cast(DataType::Float64).mean().alias("ssim_mean"),
                col("l1").cast(DataType::Float64).mean().alias("l1_mean"),
                col("coverage").cast(DataType::Float64).mean().alias("coverage_mean"),
            ])
            .collect()?;
        let f = |name: &str| -> Result<f64> { Ok(df.column(name)?.f64()?.get(0).unwrap_or(f64::NAN)) };
        Ok(QualitySummary {
            views: df.column("views")?.u64()?.get(0).unwrap_or(0),
            psnr_mean: f("psnr_mean")?,
            psnr_median: f("psnr_median")?,
            ssim_mean: f("ssim_mean")?,
            l1_mean: f("l1_mean")?,
            coverage_mean: f("coverage_mean")?,
        })
    }
}

/// "1,234,567".
pub fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn size(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 30 => format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64),
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / (1u64 << 10) as f64),
        b => format!("{b} B"),
    }
}

/// What one row of a dataset is, from its schema file's `row` (`episode x step x view`).
fn one_row_per(dataset_name: &str) -> String {
    dataset::spec(dataset_name)
        .ok()
        .and_then(|s| serde_json::from_str::<serde_json::Value>(s.source).ok())
        .and_then(|v| v.get("row").and_then(|r| r.as_str()).map(|r| r.replace(" x ", " × ")))
        .unwrap_or_default()
}

/// The heading of the counts table: `verify` finds the table by it.
const CONTENTS: &str = "## Contents";

/// The card's text. `m.card` is not read (the card's own checksum is recorded after it is written).
pub fn write_card(m: &ReleaseManifest, quality: Option<&QualitySummary>) -> String {
    let mut s = String::new();
    let w = &mut s;
    let _ = writeln!(w, "# {} {}\n", m.name, m.version);
    let _ = writeln!(
        w,
        "A dataset release made by {} from the pipeline `{}` (`{PIPELINE_FILE}` in this directory). \
         Every dataset is a directory of Parquet parts (`part-IIIII-of-NNNNN.parquet`, one per shard) \
         with the manifest that produced them (`_manifest.json`: configuration, input fingerprints, \
         size and sha256 of each part). Columns are plain Arrow types: any Parquet reader opens them.\n",
        m.tool.describe(),
        m.pipeline.name
    );
    let _ = writeln!(w, "## Licence and attribution\n");
    let _ = writeln!(w, "- Licence: {}", m.licence);
    let attribution = if m.attribution.trim().is_empty() { "none given" } else { m.attribution.as_str() };
    let _ = writeln!(w, "- Attribution: {attribution}\n");
    let _ = writeln!(
        w,
        "The terms of the inputs (scene meshes, episode files, captures, model weights) apply to what is \
         derived from them; the releaser stated them above.\n"
    );

    let _ = writeln!(w, "{CONTENTS}\n");
    let _ = writeln!(w, "| dataset | rows | parts | size | schema | one row per |");
    let _ = writeln!(w, "|---|---:|---:|---:|---|---|");
    for (name, d) in &m.datasets {
        let row = one_row_per(name);
        let _ = writeln!(
            w,
            "| `{name}` | {} | {} | {} | v{} | {row} |",
            thousands(d.rows),
            d.parts.len(),
            size(d.bytes),
            d.schema_version
        );
    }
    let _ = writeln!(w);
    for name in m.datasets.keys() {
        if let Ok(spec) = dataset::spec(name) {
            let _ = writeln!(w, "- `{name}`: {}", spec.description);
        }
    }
    let _ = writeln!(w);
    let archives: Vec<&str> = m.datasets.values().filter_map(|d| d.archive.as_ref().map(|a| a.file.as_str())).collect();
    if !archives.is_empty() {
        let _ = writeln!(
            w,
            "Each dataset is also one archive, `<dataset>.tar.zst` (the same files; `tar --zstd -xf {}`).\n",
            archives[0]
        );
    }

    if let Some(q) = quality {
        let _ = writeln!(w, "## Render quality\n");
        let _ = writeln!(
            w,
            "Over the {} rendered views of `quality` (rendered against the ground truth at candidate waypoints):\n",
            thousands(q.views)
        );
        let _ = writeln!(w, "| PSNR mean | PSNR median | SSIM mean | L1 mean | coverage mean |");
        let _ = writeln!(w, "|---:|---:|---:|---:|---:|");
        let _ = writeln!(
            w,
            "| {:.2} dB | {:.2} dB | {:.4} | {:.4} | {:.3} |\n",
            q.psnr_mean, q.psnr_median, q.ssim_mean, q.l1_mean, q.coverage_mean
        );
    }

    let example = ["trajectories", "quality", "episodes"]
        .iter()
        .find(|d| m.datasets.contains_key(**d))
        .map(|d| d.to_string())
        .or_else(|| m.datasets.keys().next().cloned())
        .unwrap_or_default();
    let _ = writeln!(w, "## Loading\n");
    let _ = writeln!(w, "Run from this directory (or put its path in front of the dataset names).\n");
    let _ = writeln!(w, "polars:\n\n```python\nimport polars as pl");
    let _ = writeln!(w, "df = pl.scan_parquet(\"{example}/*.parquet\").collect()\nprint(df.shape)\n```\n");
    let _ = writeln!(w, "pyarrow:\n\n```python\nimport pyarrow.dataset as ds");
    let _ = writeln!(
        w,
        "table = ds.dataset(\"{example}\", format=\"parquet\", exclude_invalid_files=True).to_table()\nprint(table.num_rows)\n```\n"
    );
    let _ = writeln!(w, "duckdb:\n\n```python\nimport duckdb");
    let _ = writeln!(w, "duckdb.sql(\"select count(*) from '{example}/*.parquet'\").show()\n```\n");

    let _ = writeln!(w, "## Checking\n");
    let _ = writeln!(w, "```sh\nsha256sum -c {CHECKSUMS}             # every file, with coreutils alone");
    let _ = writeln!(
        w,
        "unitedvln verify .                   # checksums, schema versions, this card's counts\n\
         unitedvln verify . --rebuild         # reruns {PIPELINE_FILE} and compares every byte\n```\n"
    );
    let dependent: Vec<(&String, &String)> =
        m.datasets.iter().filter_map(|(n, d)| d.machine_dependent.as_ref().map(|why| (n, why))).collect();
    if dependent.is_empty() {
        let _ = writeln!(w, "A rebuild gives the same bytes for every dataset.\n");
    } else {
        let _ = writeln!(w, "A rebuild gives the same bytes for every dataset except, on other hardware:\n");
        for (n, why) in dependent {
            let _ = writeln!(w, "- `{n}`: {why}");
        }
        let _ = writeln!(w);
    }

    let _ = writeln!(w, "## Seeds and weights\n");
    for (k, v) in &m.seeds {
        let _ = writeln!(w, "- `{k}` = {v}");
    }
    for wr in &m.weights {
        let what = match (wr.weights.get("sha256"), wr.weights.get("random_seed")) {
            (Some(sha), _) => format!("weights file with sha256 {}", sha.as_str().unwrap_or_default()),
            (None, Some(seed)) => format!("seeded random weights (seed {seed}; the features are meaningless)"),
            _ => wr.weights.to_string(),
        };
        let _ = writeln!(w, "- {} computed with {what}", wr.datasets.join(", "));
    }
    let _ = writeln!(
        w,
        "\nEverything above is recorded in `{RELEASE_MANIFEST}` (with the size and sha256 of every part); `{CARD}` is \
         generated from it."
    );
    s
}

/// A dataset line of the counts table: rows and parts, as the card states them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CardCount {
    pub rows: u64,
    pub parts: u64,
}

/// The counts table of a card: dataset → (rows, parts). Lines that do not parse are left out
/// (the caller reports a dataset missing from the table).
pub fn read_counts(card: &str) -> BTreeMap<String, CardCount> {
    let mut out = BTreeMap::new();
    let Some(start) = card.find(CONTENTS) else { return out };
    for line in card[start..].lines().skip(1) {
        if line.starts_with("## ") {
            break;
        }
        let cells: Vec<&str> = line.trim().trim_matches('|').split('|').map(str::trim).collect();
        if cells.len() < 3 {
            continue;
        }
        let Some(name) = cells[0].strip_prefix('`').and_then(|c| c.strip_suffix('`')) else { continue };
        let number = |c: &str| c.replace(',', "").parse::<u64>().ok();
        if let (Some(rows), Some(parts)) = (number(cells[1]), number(cells[2])) {
            out.insert(name.to_string(), CardCount { rows, parts });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thousands_separators() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1000), "1,000");
        assert_eq!(thousands(1234567), "1,234,567");
    }

    #[test]
    fn counts_table_reads_back() {
        let card = "# x\n\n## Contents\n\n| dataset | rows | parts |\n|---|---:|---:|\n| `a` | 1,234 | 3 | 1 KiB |\n| `b` | 7 | 1 |\n\n## Loading\n| `c` | 9 | 9 |\n";
        let c = read_counts(card);
        assert_eq!(c.len(), 2);
        assert_eq!(c["a"], CardCount { rows: 1234, parts: 3 });
        assert_eq!(c["b"], CardCount { rows: 7, parts: 1 });
    }
}
