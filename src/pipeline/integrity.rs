//! Integrity of finished datasets: are all parts of the recorded shard count there, and is
//! every part the file its manifest describes (size and sha256)?
//!
//! Used by `unitedvln verify`, by `inspect` (completeness), by `report` (refuses an
//! incomplete `quality`), by every stage for the input parts it reads, and by `run --verify`
//! before it skips a part.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use rayon::prelude::*;

use super::manifest::{Manifest, PartEntry};
use crate::dataset::io::sha256_file;
use crate::dataset::part_name;

/// Whether a manifest's sha256 field is a well-formed digest (64 lowercase hex digits).
fn well_formed(sha: &str) -> bool {
    sha.len() == 64 && sha.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// Files this process hashed (wrote or verified), with the size and modification time they
/// had then: a part that several stages of one run read, or that the run itself wrote, is
/// hashed once, not once per reader.
static HASHED: std::sync::Mutex<BTreeMap<PathBuf, (String, u64, Option<std::time::SystemTime>)>> =
    std::sync::Mutex::new(BTreeMap::new());

fn stamp(path: &Path) -> Option<(u64, Option<std::time::SystemTime>)> {
    std::fs::metadata(path).ok().map(|m| (m.len(), m.modified().ok()))
}

/// Records that `path` has content hash `sha256` as it is now.
pub fn hashed(path: &Path, sha256: &str) {
    if let Some((len, mtime)) = stamp(path) {
        HASHED.lock().unwrap_or_else(|e| e.into_inner()).insert(path.to_path_buf(), (sha256.to_string(), len, mtime));
    }
}

/// Whether this process already hashed `path` to `sha256` and it has not changed since.
fn known(path: &Path, sha256: &str) -> bool {
    let map = HASHED.lock().unwrap_or_else(|e| e.into_inner());
    match (map.get(path), stamp(path)) {
        (Some((sha, len, mtime)), Some((l, m))) => sha == sha256 && *len == l && *mtime == m && mtime.is_some(),
        _ => false,
    }
}

/// Checks one part file against its manifest entry: present, same size, and (with `hash`)
/// same sha256. Returns what is wrong, in words.
pub fn check_part(path: &Path, entry: &PartEntry, hash: bool) -> Option<String> {
    if !well_formed(&entry.info.sha256) {
        return Some(format!("the manifest records an invalid sha256 '{}'", entry.info.sha256));
    }
    let size = match std::fs::metadata(path) {
        Ok(m) => m.len(),
        Err(_) => return Some("listed in the manifest but the file is missing".to_string()),
    };
    if size != entry.info.bytes {
        return Some(format!("{size} bytes, the manifest records {}", entry.info.bytes));
    }
    if hash && !known(path, &entry.info.sha256) {
        match sha256_file(path) {
            Ok(sha) if sha == entry.info.sha256 => hashed(path, &sha),
            Ok(sha) => {
                return Some(format!(
                    "sha256 {sha} differs from the manifest's {} (the file changed after it was written)",
                    entry.info.sha256
                ))
            }
            Err(e) => return Some(format!("cannot be read: {e:#}")),
        }
    }
    None
}

/// An input part a stage is about to read: the file its manifest describes, or an error that
/// says what to do.
pub fn check_input(path: &Path, dataset: &str, entry: &PartEntry) -> Result<()> {
    if let Some(problem) = check_part(path, entry, true) {
        bail!(
            "{}: {problem}. The {dataset} dataset is damaged; `unitedvln verify` lists every damaged part, \
             and rerunning the stage that writes {dataset} with --force rebuilds it",
            path.display()
        );
    }
    Ok(())
}

/// Which parts of a dataset are there and which are not.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Completeness {
    pub shards: u32,
    /// Part names of the recorded shard count that are recorded and on disk.
    pub present: Vec<String>,
    /// Part names of the recorded shard count that are not recorded or not on disk.
    pub missing: Vec<String>,
    /// Parquet files in the directory that the manifest does not list (another shard count,
    /// or not written by unitedvln).
    pub unlisted: Vec<String>,
}

impl Completeness {
    pub fn of(dir: &Path, m: &Manifest) -> Result<Completeness> {
        let mut c = Completeness { shards: m.shards, present: Vec::new(), missing: Vec::new(), unlisted: Vec::new() };
        for i in 0..m.shards {
            let name = part_name(i, m.shards);
            if m.part(i, m.shards).is_some() && dir.join(&name).exists() {
                c.present.push(name);
            } else {
                c.missing.push(name);
            }
        }
        for p in crate::inspect::parts(dir)? {
            let name = p.file_name().unwrap_or_default().to_string_lossy().to_string();
            if !m.parts.contains_key(&name) {
                c.unlisted.push(name);
            }
        }
        Ok(c)
    }

    pub fn is_complete(&self) -> bool {
        self.missing.is_empty()
    }

    /// One line for people: "complete (3 of 3 parts)" or "INCOMPLETE: 1 of 3 parts missing (…)".
    pub fn describe(&self) -> String {
        let total = self.shards as usize;
        let mut s = if self.is_complete() {
            format!("complete ({total} of {total} part{})", plural(total as u64))
        } else {
            format!(
                "INCOMPLETE: {} of {total} part{} missing ({})",
                self.missing.len(),
                plural(total as u64),
                abbreviate(&self.missing, 6)
            )
        };
        if !self.unlisted.is_empty() {
            let _ = write!(
                s,
                "; {} Parquet file{} not in the manifest ({})",
                self.unlisted.len(),
                if self.unlisted.len() == 1 { "" } else { "s" },
                abbreviate(&self.unlisted, 3)
            );
        }
        s
    }
}

/// "a, b, c and 4 more".
fn abbreviate(names: &[String], n: usize) -> String {
    if names.len() <= n {
        names.join(", ")
    } else {
        format!("{} and {} more", names[..n].join(", "), names.len() - n)
    }
}

/// The result of verifying one dataset.
#[derive(Debug, Clone)]
pub struct DatasetCheck {
    pub dataset: String,
    pub dir: PathBuf,
    pub parts_checked: usize,
    pub bytes_checked: u64,
    /// (file, what is wrong).
    pub problems: Vec<(String, String)>,
}

/// Checks every part of a dataset directory against its manifest: every part of the recorded
/// shard count is listed and present, sizes and sha256 match, and no Parquet file is there
/// that the manifest does not list.
pub fn verify_dataset(dir: &Path) -> Result<DatasetCheck> {
    let dataset = dir.file_name().unwrap_or_default().to_string_lossy().to_string();
    let mut check =
        DatasetCheck { dataset, dir: dir.to_path_buf(), parts_checked: 0, bytes_checked: 0, problems: Vec::new() };
    let m = match Manifest::read(dir) {
        Ok(Some(m)) => m,
        Ok(None) => {
            check.problems.push((super::manifest::MANIFEST.to_string(), "missing: nothing to verify against".into()));
            return Ok(check);
        }
        Err(e) => {
            check.problems.push((super::manifest::MANIFEST.to_string(), format!("{e:#}")));
            return Ok(check);
        }
    };
    let c = Completeness::of(dir, &m)?;
    for name in &c.missing {
        let why = if m.parts.contains_key(name) { "listed in the manifest but the file is missing" } else { "missing" };
        check.problems.push((name.clone(), why.to_string()));
    }
    for name in &c.unlisted {
        check.problems.push((name.clone(), format!("not in the manifest (it records {} shards)", m.shards)));
    }
    // Entries of another shard count (a manifest from before the count was changed).
    for (name, e) in &m.parts {
        if e.shards != m.shards {
            check
                .problems
                .push((name.clone(), format!("recorded for {} shards, the dataset has {}", e.shards, m.shards)));
        }
    }
    let present: Vec<(&String, &PartEntry)> = c.present.iter().filter_map(|n| m.parts.get(n).map(|e| (n, e))).collect();
    let results: Vec<(String, u64, Option<String>)> = present
        .par_iter()
        .map(|(name, e)| (name.to_string(), e.info.bytes, check_part(&dir.join(name), e, true)))
        .collect();
    for (name, bytes, problem) in results {
        check.parts_checked += 1;
        check.bytes_checked += bytes;
        if let Some(p) = problem {
            check.problems.push((name, p));
        }
    }
    check.problems.sort();
    Ok(check)
}

/// The dataset directories to verify: `path` itself when it holds a manifest, else its
/// subdirectories that do (an output root), narrowed to `only` when given.
pub fn datasets_under(path: &Path, only: &[String]) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        bail!("{} is not a directory", path.display());
    }
    if Manifest::path(path).exists() {
        if !only.is_empty() {
            bail!("{} is a dataset directory; name datasets only after an output root", path.display());
        }
        return Ok(vec![path.to_path_buf()]);
    }
    if !only.is_empty() {
        let mut out = Vec::new();
        for d in only {
            let dir = path.join(d);
            if !Manifest::path(&dir).exists() {
                bail!("{}: no dataset {d} here (no {})", path.display(), Manifest::path(&dir).display());
            }
            out.push(dir);
        }
        return Ok(out);
    }
    let subs = crate::inspect::dataset_dirs(path)?;
    if subs.is_empty() {
        bail!("{} holds no datasets (no {} below it)", path.display(), super::manifest::MANIFEST);
    }
    Ok(subs)
}

/// `unitedvln verify`: the report text and whether everything matched.
pub fn verify(path: &Path, only: &[String]) -> Result<(String, bool)> {
    let mut out = String::new();
    let (mut bad, mut total) = (0usize, 0usize);
    let mut bytes = 0u64;
    for dir in datasets_under(path, only)? {
        let c = verify_dataset(&dir)?;
        total += 1;
        bytes += c.bytes_checked;
        if c.problems.is_empty() {
            writeln!(
                out,
                "{}: ok ({} part{}, {:.1} MiB, sizes and sha256 match)",
                c.dataset,
                c.parts_checked,
                plural(c.parts_checked as u64),
                mib(c.bytes_checked)
            )?;
        } else {
            bad += 1;
            writeln!(
                out,
                "{}: {} problem{}",
                c.dataset,
                c.problems.len(),
                if c.problems.len() == 1 { "" } else { "s" }
            )?;
            for (file, why) in &c.problems {
                writeln!(out, "  {}: {why}", c.dir.join(file).display())?;
            }
        }
    }
    if bad == 0 {
        writeln!(
            out,
            "verified {total} dataset{}, {:.1} MiB: all parts match their manifests",
            plural(total as u64),
            mib(bytes)
        )?;
    } else {
        writeln!(out, "{bad} of {total} dataset{} damaged or incomplete", plural(total as u64))?;
    }
    Ok((out, bad == 0))
}

/// "s" for a count other than one, for the nouns of messages ("1 part", "2 parts").
pub(crate) fn plural(n: u64) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

fn mib(b: u64) -> f64 {
    b as f64 / (1 << 20) as f64
}
