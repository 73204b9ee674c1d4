//! Dataset releases. `unitedvln release` copies finished datasets of an output root into a
//! new, immutable directory with a release manifest (`release.json`: every part's size and
//! sha256, schema versions, tool version and source commit, the pipeline file, seeds, the
//! weights used, licence and attribution), a generated dataset card (`README.md`) and
//! `SHA256SUMS`. `unitedvln verify` on such a directory checks all of it ([`check`]), and
//! `--rebuild` reruns the recorded pipeline and compares bytes ([`rebuild`]).
//!
//! A release is a plain directory (rsync, a web server or a dataset hub can serve it); with
//! `--tar` each dataset is also one `<dataset>.tar.zst` ([`archive`]).

pub mod archive;
pub mod card;
pub mod check;
pub mod manifest;
pub mod rebuild;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use sha2::{Digest, Sha256};

use crate::dataset::{self, temporary};
use crate::inspect::dataset_dirs;
use crate::pipeline::integrity::Completeness;
use crate::pipeline::manifest::{Manifest, MANIFEST};
use crate::pipeline::{config_hash, input_fingerprint, PipelineConfig, StageName};
use manifest::*;
pub use manifest::{is_release, ReleaseManifest};

/// What `unitedvln release` was asked for.
#[derive(Debug, Clone)]
pub struct ReleaseRequest {
    pub root: PathBuf,
    /// The pipeline file that made the root: copied in, and checked against every dataset's
    /// configuration hash so that `verify --rebuild` reruns what really made the data.
    pub pipeline: PathBuf,
    pub name: String,
    pub version: String,
    pub out: PathBuf,
    /// Datasets to release; empty: every dataset of the root.
    pub datasets: Vec<String>,
    pub tar: bool,
    pub licence: String,
    pub attribution: String,
}

/// The datasets whose bytes depend on the CPU they were computed on: gemm, under candle,
/// chooses its kernels and cache blocking from the CPU.
const CLIP_STAGES: [StageName; 3] = [StageName::Encode, StageName::Targets, StageName::Fuse];

fn single_line(what: &str, v: &str) -> Result<()> {
    if v.trim().is_empty() {
        bail!("{what} must not be empty");
    }
    if v.chars().any(|c| c.is_control()) {
        bail!("{what} must be one line of text");
    }
    Ok(())
}

/// Copies `src` to `dst` and returns the size and sha256 of the bytes written: what the
/// release holds is what was hashed, whatever happens to the source afterwards.
fn copy_hashing(src: &Path, dst: &Path) -> Result<(u64, String)> {
    let mut r = File::open(src).with_context(|| format!("opening {}", src.display()))?;
    let mut w = File::create(dst).with_context(|| format!("creating {}", dst.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = r.read(&mut buf).with_context(|| format!("reading {}", src.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        w.write_all(&buf[..n]).with_context(|| format!("writing {}", dst.display()))?;
        bytes += n as u64;
    }
    w.sync_all().with_context(|| format!("syncing {}", dst.display()))?;
    Ok((bytes, hex::encode(h.finalize())))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<FileRecord> {
    let mut f = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    f.write_all(bytes).with_context(|| format!("writing {}", path.display()))?;
    f.sync_all().with_context(|| format!("syncing {}", path.display()))?;
    let file = path.file_name().unwrap_or_default().to_string_lossy().to_string();
    Ok(FileRecord { file, bytes: bytes.len() as u64, sha256: hex::encode(Sha256::digest(bytes)) })
}

/// Rows, and the dataset name and schema version in the Parquet metadata, of a part; its
/// columns are checked against the schema this build has when that is the version recorded.
pub(crate) struct PartFooter {
    pub rows: u64,
    pub dataset: Option<String>,
    pub schema_version: Option<String>,
    /// What is wrong with the columns, where they could be checked.
    pub columns: Option<String>,
}

pub(crate) fn read_footer(path: &Path, dataset_name: &str) -> Result<PartFooter> {
    let f = File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f)
        .with_context(|| format!("{}: not a readable Parquet file", path.display()))?;
    let meta = b.schema().metadata();
    let version = meta.get(dataset::schema::META_VERSION).cloned();
    let columns = match dataset::spec(dataset_name) {
        Ok(spec) if version.as_deref() == Some(spec.version.to_string().as_str()) => {
            spec.check(b.schema(), &path.display().to_string()).err().map(|e| format!("{e:#}"))
        }
        _ => None,
    };
    Ok(PartFooter {
        rows: b.metadata().file_metadata().num_rows() as u64,
        dataset: meta.get(dataset::schema::META_DATASET).cloned(),
        schema_version: version,
        columns,
    })
}

/// The stage a manifest names.
fn stage_of(m: &Manifest, dir: &Path) -> Result<StageName> {
    serde_json::from_value(serde_json::Value::String(m.stage.clone()))
        .map_err(|_| anyhow!("{}: unknown stage '{}' in {MANIFEST}", dir.display(), m.stage))
}

/// Why a dataset's bytes may differ when it is recomputed elsewhere, following its inputs.
fn machine_dependence(name: &str, manifests: &BTreeMap<String, Manifest>, seen: &mut Vec<String>) -> Option<String> {
    let m = manifests.get(name)?;
    if seen.iter().any(|s| s == name) {
        return None;
    }
    seen.push(name.to_string());
    let stage: Option<StageName> = serde_json::from_value(serde_json::Value::String(m.stage.clone())).ok();
    let gpus: Vec<String> = m
        .parts
        .values()
        .filter_map(|e| e.device.as_ref())
        .flat_map(|d| [Some(d), d.get("encoder")].into_iter().flatten())
        .filter(|d| d.get("device").and_then(|v| v.as_str()) == Some("gpu"))
        .map(|d| d.get("adapter").and_then(|v| v.as_str()).unwrap_or("a GPU").to_string())
        .collect();
    if let Some(adapter) = gpus.first() {
        return Some(format!(
            "computed on the GPU ({adapter}): another GPU, driver or the CPU path can change the last bits"
        ));
    }
    if stage.is_some_and(|s| CLIP_STAGES.contains(&s)) {
        return Some(
            "CLIP features: gemm picks its kernels and cache blocking from the CPU, so the last bits can \
             differ on another kind of CPU (same kind of CPU: same bytes)"
                .to_string(),
        );
    }
    for input in &m.inputs {
        if let Some(why) = machine_dependence(input, manifests, seen) {
            return Some(format!("computed from {input} ({why})"));
        }
    }
    None
}

/// The weights the stage manifests record (objects under a `weights` key), with the
/// datasets that used each.
fn weights_used(datasets: &BTreeMap<String, Manifest>) -> Vec<WeightsRecord> {
    fn find(v: &serde_json::Value, out: &mut Vec<serde_json::Value>) {
        match v {
            serde_json::Value::Object(map) => {
                for (k, x) in map {
                    if k == "weights" && x.is_object() {
                        out.push(x.clone());
                    } else {
                        find(x, out);
                    }
                }
            }
            serde_json::Value::Array(a) => a.iter().for_each(|x| find(x, out)),
            _ => {}
        }
    }
    let mut records: Vec<WeightsRecord> = Vec::new();
    for (name, m) in datasets {
        let mut found = Vec::new();
        find(&m.config, &mut found);
        for w in found {
            match records.iter_mut().find(|r| r.weights == w) {
                Some(r) => r.datasets.push(name.clone()),
                None => records.push(WeightsRecord { datasets: vec![name.clone()], weights: w }),
            }
        }
    }
    records
}

/// The seeds the pipeline's stages use.
fn seeds(cfg: &PipelineConfig) -> BTreeMap<String, serde_json::Value> {
    let stages = &cfg.pipeline.stages;
    let mut out = BTreeMap::new();
    if stages.contains(&StageName::Episodes) && cfg.world.kind == crate::pipeline::WorldKind::Simulator {
        out.insert("simulator.seed".into(), cfg.simulator.seed.into());
    }
    if stages.contains(&StageName::Render) {
        out.insert("render.seed".into(), cfg.render.seed.into());
    }
    if stages.iter().any(|s| CLIP_STAGES.contains(s)) {
        if let Ok(crate::encoder::Weights::Random(seed)) = cfg.encoder.resolved_weights() {
            out.insert("encoder.weights".into(), format!("random:{seed}").into());
        }
    }
    out
}

/// Checks that a dataset can be released as it is: complete, one shard count, made by this
/// pipeline file, and made from the input parts the root holds now.
fn check_releasable(
    name: &str,
    dir: &Path,
    m: &Manifest,
    cfg: &PipelineConfig,
    pipeline: &Path,
    manifests: &BTreeMap<String, Manifest>,
    root: &Path,
) -> Result<()> {
    let c = Completeness::of(dir, m)?;
    if !c.is_complete() || !c.unlisted.is_empty() {
        bail!(
            "{}: {}. A release holds complete datasets only: finish every shard (`unitedvln inspect {}` \
             names the missing parts), or leave {name} out with --datasets",
            dir.display(),
            c.describe(),
            root.display()
        );
    }
    if let Some((part, e)) = m.parts.iter().find(|(_, e)| e.shards != m.shards) {
        bail!("{}: {part} is recorded for {} shards, the dataset has {}", dir.display(), e.shards, m.shards);
    }
    let stage = stage_of(m, dir)?;
    let expected = config_hash(crate::stages::stage(stage), cfg);
    if let Some((part, e)) = m.parts.iter().find(|(_, e)| e.config_hash != expected) {
        bail!(
            "{}: {part} was made with another configuration than {} (config hash {} there, {} from this \
             pipeline file; tool {} there, {} here). Release with the pipeline file that made it, or rerun \
             the pipeline to bring the root up to date",
            dir.display(),
            pipeline.display(),
            short(&e.config_hash),
            short(&expected),
            m.tool_version,
            env!("CARGO_PKG_VERSION")
        );
    }
    if let Some(absent) = m.inputs.iter().find(|i| !manifests.contains_key(*i)) {
        tracing::warn!(
            "{}: its input dataset {absent} is not in {}, so which input parts {name} was made from is not checked",
            dir.display(),
            root.display()
        );
        return Ok(());
    }
    for (part, e) in &m.parts {
        let shas: Option<Vec<String>> = m
            .inputs
            .iter()
            .map(|input| manifests[input].parts.get(part).map(|ie| format!("{input}={}", ie.info.sha256)))
            .collect();
        let matches = shas.is_some_and(|shas| input_fingerprint(&shas) == e.input_fingerprint);
        if !m.inputs.is_empty() && !matches {
            bail!(
                "{}: {part} was made from other {} parts than those in {} now (rerun the pipeline to bring \
                 {name} up to date)",
                dir.display(),
                m.inputs.join(" and "),
                root.display()
            );
        }
    }
    Ok(())
}

fn short(sha: &str) -> &str {
    &sha[..sha.len().min(12)]
}

/// A release being built: removed on drop unless renamed into place, and on SIGTERM/SIGINT.
struct Staging {
    dir: PathBuf,
    done: bool,
}

impl Staging {
    fn new(out: &Path) -> Result<Staging> {
        // Left by a release that was killed (SIGKILL, a crash): its process no longer runs.
        temporary::remove_stale(out);
        let dir = temporary::path_for(out);
        temporary::track(&dir);
        std::fs::create_dir(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Staging { dir, done: false })
    }

    /// Renames the finished release into place; refuses (and keeps nothing) if `out` appeared
    /// meanwhile.
    fn commit(mut self, out: &Path) -> Result<()> {
        temporary::commit_tracked(&self.dir, || rename_no_replace(&self.dir, out))?;
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
            temporary::untrack(&self.dir);
        }
    }
}

/// rename(2) that fails when the target exists (even as an empty directory, which a plain
/// rename would replace).
fn rename_no_replace(from: &Path, to: &Path) -> Result<()> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::ffi::OsStrExt;
        let a = std::ffi::CString::new(from.as_os_str().as_bytes())?;
        let b = std::ffi::CString::new(to.as_os_str().as_bytes())?;
        // SAFETY: both are valid NUL-terminated paths; renameat2 only reads them.
        let rc =
            unsafe { libc::renameat2(libc::AT_FDCWD, a.as_ptr(), libc::AT_FDCWD, b.as_ptr(), libc::RENAME_NOREPLACE) };
        if rc == 0 {
            return Ok(());
        }
        let e = std::io::Error::last_os_error();
        match e.raw_os_error() {
            Some(libc::EEXIST) => {
                bail!("{} appeared while the release was being built: releases are immutable", to.display())
            }
            // A file system without RENAME_NOREPLACE: fall back to a check and a rename.
            Some(libc::EINVAL) | Some(libc::ENOSYS) => {}
            _ => return Err(e).with_context(|| format!("renaming {} to {}", from.display(), to.display())),
        }
    }
    if to.exists() {
        bail!("{} appeared while the release was being built: releases are immutable", to.display());
    }
    std::fs::rename(from, to).with_context(|| format!("renaming {} to {}", from.display(), to.display()))
}

/// Marks every file under `dir` read-only: a release is not edited in place.
fn make_read_only(dir: &Path) -> Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            make_read_only(&p)?;
        } else {
            let mut perm = std::fs::metadata(&p)?.permissions();
            perm.set_readonly(true);
            std::fs::set_permissions(&p, perm)?;
        }
    }
    Ok(())
}

/// Every file under `dir`, relative and `/`-separated, sorted.
pub(crate) fn files_under(dir: &Path) -> Result<Vec<String>> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
        for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
            let p = e?.path();
            if p.is_dir() {
                walk(base, &p, out)?;
            } else {
                let rel = p.strip_prefix(base).unwrap_or(&p);
                out.push(rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort();
    Ok(out)
}

/// Builds a release; returns a summary for people.
pub fn release(req: &ReleaseRequest) -> Result<String> {
    single_line("--name", &req.name)?;
    single_line("--version", &req.version)?;
    single_line("--licence", &req.licence)?;
    if req.attribution.chars().any(|c| c.is_control()) {
        bail!("--attribution must be one line of text");
    }
    if req.out.exists() {
        bail!(
            "{} exists: releases are immutable, so a release never overwrites one. Choose another --out (a new --version)",
            req.out.display()
        );
    }
    if !req.root.is_dir() {
        bail!("{} is not a directory (the output root of a run)", req.root.display());
    }
    let started = std::time::Instant::now();
    let cfg = PipelineConfig::load(&req.pipeline)?;
    let pipeline_text = std::fs::read(&req.pipeline).with_context(|| format!("reading {}", req.pipeline.display()))?;

    let mut manifests = BTreeMap::new();
    for dir in dataset_dirs(&req.root)? {
        let name = dir.file_name().unwrap_or_default().to_string_lossy().to_string();
        if let Some(m) = Manifest::read(&dir)? {
            manifests.insert(name, m);
        }
    }
    if manifests.is_empty() {
        bail!("{} holds no datasets (no {MANIFEST} below it)", req.root.display());
    }
    let names: Vec<String> = if req.datasets.is_empty() {
        manifests.keys().cloned().collect()
    } else {
        for d in &req.datasets {
            if !manifests.contains_key(d) {
                bail!(
                    "--datasets: {} has no dataset {d} (it has {})",
                    req.root.display(),
                    manifests.keys().cloned().collect::<Vec<_>>().join(", ")
                );
            }
        }
        let mut v = req.datasets.clone();
        v.sort();
        v.dedup();
        v
    };
    for name in &names {
        check_releasable(name, &req.root.join(name), &manifests[name], &cfg, &req.pipeline, &manifests, &req.root)?;
    }

    if let Some(parent) = req.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let staging = Staging::new(&req.out)?;
    let tmp = staging.dir.clone();

    let mut datasets = BTreeMap::new();
    for name in &names {
        let src = req.root.join(name);
        let m = &manifests[name];
        let dst = tmp.join(name);
        std::fs::create_dir(&dst)?;
        let mut parts = BTreeMap::new();
        let (mut rows, mut bytes) = (0u64, 0u64);
        for (part, e) in &m.parts {
            let from = src.join(part);
            let (n, sha) = copy_hashing(&from, &dst.join(part))?;
            if n != e.info.bytes || sha != e.info.sha256 {
                bail!(
                    "{}: {n} bytes with sha256 {sha}, its manifest records {} bytes with sha256 {} (the file changed \
                     after it was written). `unitedvln verify {}` lists every damaged part; rerunning the stage with \
                     --force rebuilds it",
                    from.display(),
                    e.info.bytes,
                    e.info.sha256,
                    req.root.display()
                );
            }
            let footer = read_footer(&dst.join(part), name)?;
            if footer.schema_version.as_deref() != Some(m.schema_version.to_string().as_str()) {
                bail!(
                    "{}: its Parquet metadata says schema version {}, its manifest v{}",
                    from.display(),
                    footer.schema_version.as_deref().unwrap_or("(none)"),
                    m.schema_version
                );
            }
            if let Some(problem) = footer.columns {
                bail!("{problem}");
            }
            rows += footer.rows;
            bytes += n;
            parts.insert(part.clone(), PartRecord { rows: footer.rows, bytes: n, sha256: sha });
        }
        let manifest_bytes = std::fs::read(Manifest::path(&src))?;
        let mut manifest_record = write_file(&dst.join(MANIFEST), &manifest_bytes)?;
        manifest_record.file = format!("{name}/{MANIFEST}");
        let archive = if req.tar {
            let file = format!("{name}.tar.zst");
            let mut entries = vec![(format!("{name}/{MANIFEST}"), dst.join(MANIFEST))];
            entries.extend(parts.keys().map(|p| (format!("{name}/{p}"), dst.join(p))));
            archive::write_tar_zst(&tmp.join(&file), &entries)?;
            let (n, sha) = (std::fs::metadata(tmp.join(&file))?.len(), dataset::io::sha256_file(&tmp.join(&file))?);
            Some(FileRecord { file, bytes: n, sha256: sha })
        } else {
            None
        };
        datasets.insert(
            name.clone(),
            DatasetRecord {
                stage: m.stage.clone(),
                schema_version: m.schema_version,
                shards: m.shards,
                rows,
                bytes,
                manifest: manifest_record,
                parts,
                archive,
                machine_dependent: machine_dependence(name, &manifests, &mut Vec::new()),
            },
        );
    }

    let mut pipeline_record = write_file(&tmp.join(PIPELINE_FILE), &pipeline_text)?;
    pipeline_record.file = PIPELINE_FILE.to_string();
    let released: BTreeMap<String, Manifest> = names.iter().map(|n| (n.clone(), manifests[n].clone())).collect();
    let mut m = ReleaseManifest {
        format: FORMAT.to_string(),
        name: req.name.trim().to_string(),
        version: req.version.trim().to_string(),
        licence: req.licence.trim().to_string(),
        attribution: req.attribution.trim().to_string(),
        tool: ToolRecord::this_build(),
        pipeline: PipelineRecord {
            name: cfg.pipeline.name.clone(),
            stages: cfg.pipeline.stages.iter().map(|s| s.as_str().to_string()).collect(),
            file: pipeline_record,
        },
        seeds: seeds(&cfg),
        weights: weights_used(&released),
        datasets,
        card: FileRecord { file: CARD.to_string(), bytes: 0, sha256: String::new() },
    };
    let quality = match m.datasets.get("quality") {
        Some(q) => {
            let parts: Vec<PathBuf> = q.parts.keys().map(|p| tmp.join("quality").join(p)).collect();
            Some(card::QualitySummary::of(&parts).context("the quality summary of the card")?)
        }
        None => None,
    };
    let card_text = card::write_card(&m, quality.as_ref());
    m.card = write_file(&tmp.join(CARD), card_text.as_bytes())?;
    let json = serde_json::to_string_pretty(&m)? + "\n";
    let release_record = write_file(&tmp.join(RELEASE_MANIFEST), json.as_bytes())?;

    // SHA256SUMS last: it covers every other file, in `sha256sum -c` format. The hashes are
    // those taken while the files were written (a release can be terabytes: no second read);
    // a file without one would be hashed here.
    let mut known: BTreeMap<String, String> = BTreeMap::new();
    for (name, d) in &m.datasets {
        known.extend(d.parts.iter().map(|(part, r)| (format!("{name}/{part}"), r.sha256.clone())));
        known.insert(d.manifest.file.clone(), d.manifest.sha256.clone());
        if let Some(a) = &d.archive {
            known.insert(a.file.clone(), a.sha256.clone());
        }
    }
    for r in [&m.pipeline.file, &m.card, &release_record] {
        known.insert(r.file.clone(), r.sha256.clone());
    }
    let mut sums = String::new();
    for rel in files_under(&tmp)? {
        let sha = match known.remove(&rel) {
            Some(sha) => sha,
            None => dataset::io::sha256_file(&tmp.join(&rel))?,
        };
        sums.push_str(&format!("{sha}  {rel}\n"));
    }
    write_file(&tmp.join(CHECKSUMS), sums.as_bytes())?;
    make_read_only(&tmp)?;
    staging.commit(&req.out)?;

    let total: u64 = m.datasets.values().map(|d| d.bytes).sum();
    let mut out = String::new();
    for (name, d) in &m.datasets {
        out.push_str(&format!(
            "{name}: {} part{}, {} row{}, {:.1} MiB{}\n",
            d.parts.len(),
            crate::pipeline::integrity::plural(d.parts.len() as u64),
            card::thousands(d.rows),
            crate::pipeline::integrity::plural(d.rows),
            d.bytes as f64 / (1u64 << 20) as f64,
            if d.archive.is_some() { " (+ .tar.zst)" } else { "" }
        ));
    }
    out.push_str(&format!(
        "released {} {} to {}: {} dataset{}, {:.1} MiB, in {:.1} s (check it with `unitedvln verify {}`)\n",
        m.name,
        m.version,
        req.out.display(),
        m.datasets.len(),
        if m.datasets.len() == 1 { "" } else { "s" },
        total as f64 / (1u64 << 20) as f64,
        started.elapsed().as_secs_f64(),
        req.out.display()
    ));
    Ok(out)
}
