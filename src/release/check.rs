//! `unitedvln verify RELEASE`: every checksum (parts, manifests, pipeline file, card,
//! archives, `SHA256SUMS`), every schema version (release manifest, dataset manifests,
//! Parquet metadata, columns), and the card's counts against the parts. Reports every
//! mismatch, naming the file, rather than stopping at the first.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use rayon::prelude::*;

use super::manifest::*;
use super::{card, files_under, read_footer};
use crate::dataset::{self, part_name};
use crate::pipeline::manifest::{Manifest, MANIFEST};

/// Problems found, by what they belong to (a dataset, or the release itself).
#[derive(Default)]
struct Problems(BTreeMap<String, Vec<(String, String)>>);

impl Problems {
    fn add(&mut self, scope: &str, file: &str, why: impl Into<String>) {
        self.0.entry(scope.to_string()).or_default().push((file.to_string(), why.into()));
    }

    fn of(&self, scope: &str) -> &[(String, String)] {
        self.0.get(scope).map_or(&[], |v| v.as_slice())
    }
}

/// Size and sha256 of every file of the release, hashed once and in parallel.
type Hashes = BTreeMap<String, Result<(u64, String), String>>;

fn hash_all(dir: &Path, files: &[String]) -> Hashes {
    files
        .par_iter()
        .map(|rel| {
            let p = dir.join(rel);
            let r = std::fs::metadata(&p)
                .map_err(|e| e.to_string())
                .and_then(|m| dataset::io::sha256_file(&p).map(|sha| (m.len(), sha)).map_err(|e| format!("{e:#}")));
            (rel.clone(), r)
        })
        .collect()
}

/// Checks one file against what the release manifest records for it.
fn check_file(hashes: &Hashes, listed: &mut BTreeSet<String>, problems: &mut Problems, scope: &str, r: &FileRecord) {
    listed.insert(r.file.clone());
    match hashes.get(&r.file) {
        None => problems.add(scope, &r.file, "missing (the release manifest lists it)"),
        Some(Err(e)) => problems.add(scope, &r.file, format!("cannot be read: {e}")),
        Some(Ok((bytes, sha))) => {
            if *bytes != r.bytes {
                problems.add(scope, &r.file, format!("{bytes} bytes, the release manifest records {}", r.bytes));
            } else if *sha != r.sha256 {
                problems.add(scope, &r.file, format!("sha256 {sha} differs from the release manifest's {}", r.sha256));
            }
        }
    }
}

/// The dataset manifest inside the release agrees with the release manifest.
fn check_dataset_manifest(dir: &Path, name: &str, d: &DatasetRecord, problems: &mut Problems) {
    let file = format!("{name}/{MANIFEST}");
    let m = match Manifest::read(&dir.join(name)) {
        Ok(Some(m)) => m,
        Ok(None) => return, // Reported as missing by the checksum check.
        Err(e) => return problems.add(name, &file, format!("{e:#}")),
    };
    if m.schema_version != d.schema_version {
        problems.add(
            name,
            &file,
            format!("schema version {}, the release manifest records {}", m.schema_version, d.schema_version),
        );
    }
    if m.shards != d.shards {
        problems.add(name, &file, format!("{} shards, the release manifest records {}", m.shards, d.shards));
    }
    for (part, pr) in &d.parts {
        match m.parts.get(part) {
            None => problems.add(name, &file, format!("does not list {part}")),
            Some(e) if e.info.sha256 != pr.sha256 || e.info.bytes != pr.bytes => problems.add(
                name,
                &file,
                format!("records {part} with sha256 {}, the release manifest {}", e.info.sha256, pr.sha256),
            ),
            Some(_) => {}
        }
    }
    for part in m.parts.keys().filter(|p| !d.parts.contains_key(*p)) {
        problems.add(name, &file, format!("lists {part}, which the release does not hold"));
    }
}

/// Rows, dataset name, schema version and columns of every part; returns the rows they hold
/// (None when a part cannot be read).
fn check_parts(dir: &Path, name: &str, d: &DatasetRecord, problems: &mut Problems) -> Option<u64> {
    let mut rows = Some(0u64);
    for (part, pr) in &d.parts {
        let file = format!("{name}/{part}");
        let path = dir.join(&file);
        if !path.is_file() {
            rows = None;
            continue;
        }
        let footer = match read_footer(&path, name) {
            Ok(f) => f,
            Err(e) => {
                problems.add(name, &file, format!("{e:#}"));
                rows = None;
                continue;
            }
        };
        if footer.rows != pr.rows {
            problems.add(name, &file, format!("{} rows, the release manifest records {}", footer.rows, pr.rows));
        }
        if footer.dataset.as_deref() != Some(name) {
            problems.add(
                name,
                &file,
                format!("its Parquet metadata names dataset {}", footer.dataset.as_deref().unwrap_or("(none)")),
            );
        }
        if footer.schema_version.as_deref() != Some(d.schema_version.to_string().as_str()) {
            problems.add(
                name,
                &file,
                format!(
                    "schema version {} in its Parquet metadata, the release manifest records {}",
                    footer.schema_version.as_deref().unwrap_or("(none)"),
                    d.schema_version
                ),
            );
        }
        if let Some(c) = footer.columns {
            problems.add(name, &file, c);
        }
        rows = rows.map(|r| r + footer.rows);
    }
    let expected: BTreeSet<String> = (0..d.shards).map(|i| part_name(i, d.shards)).collect();
    let recorded: BTreeSet<String> = d.parts.keys().cloned().collect();
    for p in expected.difference(&recorded) {
        problems.add(
            name,
            &format!("{name}/{p}"),
            format!("missing: the release manifest records {} shards but not this part", d.shards),
        );
    }
    for p in recorded.difference(&expected) {
        problems.add(name, &format!("{name}/{p}"), format!("not a part name of {} shards", d.shards));
    }
    let (sum_rows, sum_bytes): (u64, u64) = d.parts.values().fold((0, 0), |(r, b), p| (r + p.rows, b + p.bytes));
    if sum_rows != d.rows || sum_bytes != d.bytes {
        problems.add(
            name,
            RELEASE_MANIFEST,
            format!(
                "records {} rows and {} bytes for {name}, its parts' entries add up to {sum_rows} and {sum_bytes}",
                d.rows, d.bytes
            ),
        );
    }
    rows
}

/// The archive holds the dataset's manifest and parts, each with its recorded sha256.
fn check_archive(dir: &Path, name: &str, d: &DatasetRecord, a: &FileRecord, problems: &mut Problems) {
    let path = dir.join(&a.file);
    if !path.is_file() {
        return; // Reported as missing by the checksum check.
    }
    let members = match super::archive::read_tar_zst(&path) {
        Ok(m) => m,
        Err(e) => return problems.add(name, &a.file, format!("{e:#}")),
    };
    let mut expected: BTreeMap<String, String> =
        d.parts.iter().map(|(p, r)| (format!("{name}/{p}"), r.sha256.clone())).collect();
    expected.insert(d.manifest.file.clone(), d.manifest.sha256.clone());
    let found: BTreeMap<String, String> = members.into_iter().map(|m| (m.name, m.sha256)).collect();
    for (member, sha) in &expected {
        match found.get(member) {
            None => problems.add(name, &a.file, format!("does not hold {member}")),
            Some(s) if s != sha => problems.add(name, &a.file, format!("holds a {member} with sha256 {s}, not {sha}")),
            Some(_) => {}
        }
    }
    for member in found.keys().filter(|m| !expected.contains_key(*m)) {
        problems.add(name, &a.file, format!("holds {member}, which the release does not list"));
    }
}

/// The card's counts table against the release manifest and the parts.
fn check_card(dir: &Path, m: &ReleaseManifest, actual_rows: &BTreeMap<String, Option<u64>>, problems: &mut Problems) {
    let Ok(text) = std::fs::read_to_string(dir.join(CARD)) else { return }; // Missing: reported by the checksum check.
    let counts = card::read_counts(&text);
    for (name, d) in &m.datasets {
        let Some(c) = counts.get(name) else {
            problems.add("release", CARD, format!("its contents table has no line for {name}"));
            continue;
        };
        let rows = actual_rows.get(name).copied().flatten().unwrap_or(d.rows);
        if c.rows != rows || c.rows != d.rows {
            problems.add(
                "release",
                CARD,
                format!("says {name} has {} rows; its parts hold {}", card::thousands(c.rows), card::thousands(rows)),
            );
        }
        if c.parts != d.parts.len() as u64 {
            problems.add(
                "release",
                CARD,
                format!("says {name} has {} parts; the release holds {}", c.parts, d.parts.len()),
            );
        }
    }
    for name in counts.keys().filter(|n| !m.datasets.contains_key(*n)) {
        problems.add("release", CARD, format!("lists {name}, which the release does not hold"));
    }
}

/// `SHA256SUMS` agrees with the files (what `sha256sum -c` checks) and covers all of them.
fn check_sums(dir: &Path, hashes: &Hashes, problems: &mut Problems) {
    let Ok(text) = std::fs::read_to_string(dir.join(CHECKSUMS)) else {
        return problems.add("release", CHECKSUMS, "missing");
    };
    let mut covered = BTreeSet::new();
    for (i, line) in text.lines().enumerate() {
        let Some((sha, file)) = line.split_once("  ") else {
            problems.add("release", CHECKSUMS, format!("line {} is not `SHA256  FILE`", i + 1));
            continue;
        };
        covered.insert(file.to_string());
        match hashes.get(file) {
            None => problems.add("release", CHECKSUMS, format!("lists {file}, which is not there")),
            Some(Ok((_, actual))) if actual != sha => {
                problems.add("release", file, format!("sha256 {actual} differs from {CHECKSUMS}'s {sha}"))
            }
            _ => {}
        }
    }
    for file in hashes.keys().filter(|f| f.as_str() != CHECKSUMS && !covered.contains(*f)) {
        problems.add("release", CHECKSUMS, format!("does not cover {file}"));
    }
}

/// `unitedvln verify` on a release directory: the report text and whether everything matched.
pub fn verify_release(dir: &Path) -> Result<(String, bool)> {
    let mut out = String::new();
    let m = match ReleaseManifest::read(dir) {
        Ok(m) => m,
        Err(e) => {
            writeln!(out, "{e:#}")?;
            return Ok((out, false));
        }
    };
    writeln!(out, "release {} {} in {}, made by {}", m.name, m.version, dir.display(), m.tool.describe())?;
    let files = files_under(dir)?;
    let hashes = hash_all(dir, &files);
    let mut problems = Problems::default();
    let mut listed: BTreeSet<String> = [RELEASE_MANIFEST.to_string(), CHECKSUMS.to_string()].into();
    check_file(&hashes, &mut listed, &mut problems, "release", &m.pipeline.file);
    check_file(&hashes, &mut listed, &mut problems, "release", &m.card);
    let mut actual_rows = BTreeMap::new();
    for (name, d) in &m.datasets {
        check_file(&hashes, &mut listed, &mut problems, name, &d.manifest);
        for (part, pr) in &d.parts {
            let r = FileRecord { file: format!("{name}/{part}"), bytes: pr.bytes, sha256: pr.sha256.clone() };
            check_file(&hashes, &mut listed, &mut problems, name, &r);
        }
        check_dataset_manifest(dir, name, d, &mut problems);
        actual_rows.insert(name.clone(), check_parts(dir, name, d, &mut problems));
        if let Some(a) = &d.archive {
            check_file(&hashes, &mut listed, &mut problems, name, a);
            check_archive(dir, name, d, a, &mut problems);
        }
    }
    check_card(dir, &m, &actual_rows, &mut problems);
    check_sums(dir, &hashes, &mut problems);
    for f in files.iter().filter(|f| !listed.contains(*f)) {
        problems.add("release", f, format!("not part of the release ({RELEASE_MANIFEST} does not list it)"));
    }

    let mut bad = 0;
    let mut bytes = 0u64;
    for (name, d) in &m.datasets {
        bytes += d.bytes;
        let known = dataset::spec(name).map(|s| s.version).ok();
        let note = match known {
            Some(v) if v == d.schema_version => String::new(),
            Some(v) => format!("; this unitedvln writes v{v}, so the columns were not checked"),
            None => "; this unitedvln does not know the dataset, so the columns were not checked".to_string(),
        };
        let p = problems.of(name);
        if p.is_empty() {
            writeln!(
                out,
                "{name}: ok ({} part{}, {} row{}, schema v{}{note}; sizes and sha256 match)",
                d.parts.len(),
                crate::pipeline::integrity::plural(d.parts.len() as u64),
                card::thousands(d.rows),
                crate::pipeline::integrity::plural(d.rows),
                d.schema_version
            )?;
        } else {
            bad += 1;
            writeln!(out, "{name}: {} problem{}", p.len(), if p.len() == 1 { "" } else { "s" })?;
            for (file, why) in p {
                writeln!(out, "  {}: {why}", dir.join(file).display())?;
            }
        }
    }
    let p = problems.of("release");
    if !p.is_empty() {
        writeln!(out, "release files: {} problem{}", p.len(), if p.len() == 1 { "" } else { "s" })?;
        for (file, why) in p {
            writeln!(out, "  {}: {why}", dir.join(file).display())?;
        }
    }
    let ok = bad == 0 && p.is_empty();
    if ok {
        writeln!(
            out,
            "verified release {} {}: {} dataset{}, {:.1} MiB; every checksum, schema version and count of the card matches",
            m.name,
            m.version,
            m.datasets.len(),
            if m.datasets.len() == 1 { "" } else { "s" },
            bytes as f64 / (1u64 << 20) as f64
        )?;
    } else {
        writeln!(out, "release {} {} does not match its manifest (see above)", m.name, m.version)?;
    }
    Ok((out, ok))
}
