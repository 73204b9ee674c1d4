//! `release.json`: what a release holds and how it was made.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// The release manifest's file name; a directory holding one is a release.
pub const RELEASE_MANIFEST: &str = "release.json";
/// The dataset card.
pub const CARD: &str = "README.md";
/// `sha256sum -c` over every other file of the release.
pub const CHECKSUMS: &str = "SHA256SUMS";
/// The copy of the pipeline file that made the datasets.
pub const PIPELINE_FILE: &str = "pipeline.toml";
/// The layout version of `release.json`; a reader refuses others.
pub const FORMAT: &str = "unitedvln-release/1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReleaseManifest {
    pub format: String,
    pub name: String,
    pub version: String,
    /// The terms of the release and of its inputs (scene meshes, episodes, weights), as the
    /// releaser stated them.
    pub licence: String,
    pub attribution: String,
    pub tool: ToolRecord,
    pub pipeline: PipelineRecord,
    /// Every seed the datasets depend on, by pipeline key.
    pub seeds: BTreeMap<String, serde_json::Value>,
    /// The weights the datasets were computed with: files by sha256, or seeded random weights.
    pub weights: Vec<WeightsRecord>,
    pub datasets: BTreeMap<String, DatasetRecord>,
    pub card: FileRecord,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolRecord {
    pub name: String,
    pub version: String,
    /// The git commit the tool was built from (`-dirty` with uncommitted changes), or `unknown`.
    pub source_commit: String,
}

impl ToolRecord {
    /// This build of unitedvln.
    pub fn this_build() -> ToolRecord {
        ToolRecord {
            name: "unitedvln".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            source_commit: env!("UNITEDVLN_SOURCE_COMMIT").into(),
        }
    }

    pub fn describe(&self) -> String {
        format!("{} {} (source commit {})", self.name, self.version, self.source_commit)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineRecord {
    /// The pipeline's `pipeline.name`.
    pub name: String,
    pub stages: Vec<String>,
    #[serde(flatten)]
    pub file: FileRecord,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRecord {
    /// Path inside the release, `/`-separated.
    pub file: String,
    pub bytes: u64,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeightsRecord {
    /// The released datasets computed with these weights.
    pub datasets: Vec<String>,
    /// What the stage manifests record: `{"path", "sha256"}` of a file, or `{"random_seed"}`.
    pub weights: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetRecord {
    pub stage: String,
    pub schema_version: u32,
    pub shards: u32,
    pub rows: u64,
    pub bytes: u64,
    /// The dataset's `_manifest.json`, copied from the output root as it was.
    pub manifest: FileRecord,
    pub parts: BTreeMap<String, PartRecord>,
    /// With `--tar`: `<dataset>.tar.zst` holding the manifest and the parts.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub archive: Option<FileRecord>,
    /// Why a rebuild on another machine may give other bytes; absent when it must not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine_dependent: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PartRecord {
    pub rows: u64,
    pub bytes: u64,
    pub sha256: String,
}

impl ReleaseManifest {
    pub fn read(release_dir: &Path) -> Result<ReleaseManifest> {
        let p = release_dir.join(RELEASE_MANIFEST);
        let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let m: ReleaseManifest =
            serde_json::from_str(&text).with_context(|| format!("{}: not a valid release manifest", p.display()))?;
        if m.format != FORMAT {
            bail!("{}: release format '{}', this unitedvln reads '{FORMAT}'", p.display(), m.format);
        }
        Ok(m)
    }
}

/// Whether a directory is a release (it holds a release manifest).
pub fn is_release(dir: &Path) -> bool {
    dir.join(RELEASE_MANIFEST).is_file()
}
