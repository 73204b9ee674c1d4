//! `_manifest.json` of a dataset: what produced each part, from what, and its content hash.
//! Updates happen under a file lock so concurrent array tasks of one job can share a root.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::dataset::{part_name, write_atomic, PartInfo};

pub const MANIFEST: &str = "_manifest.json";
const LOCK: &str = ".manifest.lock";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartEntry {
    pub shard: u32,
    pub shards: u32,
    pub config_hash: String,
    pub input_fingerprint: String,
    #[serde(flatten)]
    pub info: PartInfo,
    /// Stage-specific counts (e.g. invalid depth pixels skipped).
    #[serde(default)]
    pub stats: BTreeMap<String, u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<serde_json::Value>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub dataset: String,
    pub stage: String,
    pub schema_version: u32,
    pub tool_version: String,
    pub shards: u32,
    /// The stage's configuration as hashed (for people reading the manifest).
    pub config: serde_json::Value,
    /// Input datasets (main first).
    pub inputs: Vec<String>,
    pub parts: BTreeMap<String, PartEntry>,
}

impl Manifest {
    pub fn path(dataset_dir: &Path) -> PathBuf {
        dataset_dir.join(MANIFEST)
    }

    /// Reads the manifest of a dataset directory, if it has one.
    pub fn read(dataset_dir: &Path) -> Result<Option<Manifest>> {
        let p = Self::path(dataset_dir);
        if !p.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let m = serde_json::from_str(&text).with_context(|| format!("{}: not a valid manifest", p.display()))?;
        Ok(Some(m))
    }

    /// The manifest of an output dataset, or None (with a warning) when it cannot be read,
    /// e.g. one written by another version: its parts are then redone.
    pub fn read_or_warn(dataset_dir: &Path) -> Option<Manifest> {
        // Said once per run, not once per shard and check.
        static WARNED: std::sync::Mutex<std::collections::BTreeSet<PathBuf>> =
            std::sync::Mutex::new(std::collections::BTreeSet::new());
        match Self::read(dataset_dir) {
            Ok(m) => m,
            Err(e) => {
                if WARNED.lock().unwrap_or_else(|p| p.into_inner()).insert(dataset_dir.to_path_buf()) {
                    tracing::warn!("{e:#}; its parts will be redone");
                }
                None
            }
        }
    }

    pub fn part(&self, shard: u32, shards: u32) -> Option<&PartEntry> {
        self.parts.get(&part_name(shard, shards)).filter(|e| e.shards == shards)
    }
}

/// Holds the dataset's lock file for the life of the value.
struct Lock(File);

impl Lock {
    fn take(dataset_dir: &Path) -> Result<Lock> {
        std::fs::create_dir_all(dataset_dir)?;
        let p = dataset_dir.join(LOCK);
        let f = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&p)
            .with_context(|| format!("opening {}", p.display()))?;
        f.lock().with_context(|| format!("locking {}", p.display()))?;
        Ok(Lock(f))
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        let _ = self.0.unlock();
    }
}

/// Records a finished part. Parts written for another shard count are dropped from the
/// manifest and deleted, so a dataset never mixes two partitionings; the runner only gets
/// here with another shard count when the user asked to rebuild (`--force`).
pub fn record_part(dataset_dir: &Path, template: &Manifest, name: String, entry: PartEntry) -> Result<Manifest> {
    let _lock = Lock::take(dataset_dir)?;
    let mut m = match Manifest::read_or_warn(dataset_dir) {
        Some(m) => m,
        None => Manifest { parts: BTreeMap::new(), ..template.clone() },
    };
    m.stage = template.stage.clone();
    m.schema_version = template.schema_version;
    m.tool_version = template.tool_version.clone();
    m.config = template.config.clone();
    m.inputs = template.inputs.clone();
    m.shards = entry.shards;
    let stale: Vec<String> = m.parts.iter().filter(|(_, e)| e.shards != entry.shards).map(|(k, _)| k.clone()).collect();
    for k in stale {
        m.parts.remove(&k);
        let p = dataset_dir.join(&k);
        if std::fs::remove_file(&p).is_ok() {
            tracing::info!("removed {} (rebuilt with {} shards)", p.display(), entry.shards);
        }
    }
    m.parts.insert(name, entry);
    let text = serde_json::to_string_pretty(&m)? + "\n";
    write_atomic(&Manifest::path(dataset_dir), text.as_bytes())?;
    Ok(m)
}
