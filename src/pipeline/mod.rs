//! The pipeline runner: which stages run, over which shards, and which parts are already
//! up to date.

pub mod config;
pub mod integrity;
pub mod manifest;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use sha2::{Digest, Sha256};

pub use config::{MissingScenes, PipelineConfig, StageName, UpAxisChoice, WorldKind};
use manifest::{record_part, Manifest, PartEntry};

use crate::dataset::{self, part_name, part_path, PartInfo};

/// Everything a stage needs to produce one shard of its output.
pub struct ShardContext<'a> {
    pub config: &'a PipelineConfig,
    pub root: &'a Path,
    pub shard: u32,
    pub shards: u32,
    /// The input parts, in the order of [`Stage::inputs`].
    pub inputs: Vec<PathBuf>,
    /// Where the output part goes; the stage writes it through [`dataset::PartWriter`].
    pub output: PathBuf,
}

/// What a stage reports about a part it wrote.
pub struct ShardOutput {
    pub info: PartInfo,
    pub stats: BTreeMap<String, u64>,
    /// The device that computed the part, where that can change low bits (render: CPU or
    /// which GPU adapter).
    pub device: Option<serde_json::Value>,
}

impl ShardContext<'_> {
    /// The part of input dataset `k` (the order of [`Stage::inputs`]).
    pub fn input(&self, k: usize) -> &Path {
        &self.inputs[k]
    }
}

/// A stage reads its main input dataset (or none) and writes one. A few stages also read
/// context columns of an upstream dataset (the candidates and poses in `trajectories`);
/// those are listed after the main input and fingerprinted like it.
pub trait Stage: Sync {
    fn name(&self) -> StageName;
    /// The datasets read, main input first; a setting may add a context input (`render`
    /// reads `feature_cloud` only with `render.feature_maps`).
    fn inputs(&self, cfg: &PipelineConfig) -> &'static [&'static str];
    fn output(&self) -> &'static str;
    /// The configuration this stage's output depends on (hashed into the manifest).
    fn config(&self, cfg: &PipelineConfig) -> serde_json::Value;
    fn run_shard(&self, ctx: &ShardContext) -> Result<ShardOutput>;
    /// Checks, before any stage of the pipeline runs, what this stage will need that the
    /// configuration names (weight files, a GPU adapter), so a bad setting fails at once
    /// and not after hours of earlier stages.
    fn preflight(&self, _cfg: &PipelineConfig) -> Result<()> {
        Ok(())
    }
}

/// How `run` was asked to behave.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    pub force: bool,
    /// Run only this shard of `n`; `n` overrides the pipeline's shard count.
    pub shard: Option<(u32, u32)>,
    /// Check the sha256 of a finished part before skipping it (a damaged part is redone).
    pub verify: bool,
}

/// What happened to one part.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PartOutcome {
    Written,
    Skipped,
}

/// Parses `i/n` (0-based i).
pub fn parse_shard(s: &str) -> Result<(u32, u32)> {
    let (i, n) = s.split_once('/').ok_or_else(|| anyhow!("--shard wants i/n (e.g. 0/8), got '{s}'"))?;
    let i: u32 = i.trim().parse().map_err(|_| anyhow!("--shard: '{i}' is not a shard index"))?;
    let n: u32 = n.trim().parse().map_err(|_| anyhow!("--shard: '{n}' is not a shard count"))?;
    if n == 0 || i >= n {
        bail!("--shard {i}/{n}: the index must be in 0..{n}");
    }
    Ok((i, n))
}

/// The shard an episode belongs to: the first 8 bytes of sha256(episode_id), modulo n.
/// It depends on the id alone, so adding episodes never moves existing ones.
pub fn shard_of(episode_id: &str, shards: u32) -> u32 {
    (hash64(episode_id) % shards as u64) as u32
}

/// The first 8 bytes of sha256(`key`), big-endian.
fn hash64(key: &str) -> u64 {
    let h = Sha256::digest(key.as_bytes());
    u64::from_be_bytes(h[..8].try_into().expect("8 bytes"))
}

/// A random stream that depends on `key` alone (a seed and the identity of what it draws
/// for: a step, a candidate), so shards, thread counts and reruns draw the same numbers.
pub fn seeded_rng(key: &str) -> rand_chacha::ChaCha8Rng {
    use rand::SeedableRng;
    rand_chacha::ChaCha8Rng::seed_from_u64(hash64(key))
}

/// The hash a stage's manifest entries record for its configuration: what a rerun compares
/// to decide whether a part is up to date, and what `release` compares to tell whether a
/// pipeline file is the one that made a dataset.
pub fn config_hash(stage: &dyn Stage, cfg: &PipelineConfig) -> String {
    let v = serde_json::json!({
        "stage": stage.name().as_str(),
        "tool_version": env!("CARGO_PKG_VERSION"),
        "schema_version": dataset::spec(stage.output()).map(|s| s.version).unwrap_or(0),
        "config": stage.config(cfg),
    });
    hex::encode(Sha256::digest(v.to_string().as_bytes()))
}

/// The input fingerprint a manifest entry records, from `name=sha256` of each input part (in
/// the order of [`Stage::inputs`]): one input gives its sha256, several the sha256 of their list.
pub fn input_fingerprint(shas: &[String]) -> String {
    match shas.len() {
        0 => "none".to_string(),
        1 => shas[0].split_once('=').map_or(shas[0].as_str(), |(_, sha)| sha).to_string(),
        _ => hex::encode(Sha256::digest(shas.join(";").as_bytes())),
    }
}

/// The shard count a run uses: `--shard`'s, else the pipeline's.
fn shard_count(cfg: &PipelineConfig, opts: &RunOptions) -> u32 {
    opts.shard.map_or(cfg.shards(), |(_, n)| n)
}

/// The shards a run works on: `--shard`'s one, else all.
fn selected_shards(opts: &RunOptions, shards: u32) -> Vec<u32> {
    match opts.shard {
        Some((i, _)) => vec![i],
        None => (0..shards).collect(),
    }
}

/// A root holds one shard count per dataset: a run with another count would have to delete
/// finished parts, so it is refused unless the user asked to rebuild (`--force`).
fn check_shard_count(stage: &dyn Stage, root: &Path, shards: u32, opts: &RunOptions) -> Result<()> {
    if opts.force {
        return Ok(());
    }
    let dir = root.join(stage.output());
    let Some(m) = Manifest::read_or_warn(&dir) else { return Ok(()) };
    if m.shards != shards && !m.parts.is_empty() {
        let how = match opts.shard {
            Some((i, _)) => format!("--shard {i}/{shards}"),
            None => format!("a pipeline with {shards} shards"),
        };
        bail!(
            "{}: the {} dataset there has {} shards ({} parts written); this run asks for {shards} ({how}). \
             A root holds one shard count per dataset. Keep {} shards (--shard i/{}), pass --force to rebuild {} \
             with {shards} shards (its {}-shard parts are then deleted), or write to another --out",
            dir.display(),
            stage.output(),
            m.shards,
            m.parts.len(),
            m.shards,
            m.shards,
            stage.output(),
            m.shards
        );
    }
    Ok(())
}

/// The manifest of one of a stage's input datasets, or an error that says what to run.
fn input_manifest(stage: &dyn Stage, root: &Path, name: &str) -> Result<Manifest> {
    let dir = root.join(name);
    Manifest::read(&dir)?.ok_or_else(|| {
        anyhow!(
            "stage {}: input dataset {} has no manifest at {} (run its stage first)",
            stage.name().as_str(),
            name,
            dir.display()
        )
    })
}

/// Everything that can be checked before the first stage writes: each stage's own needs
/// (weights, device), the shard count of every output dataset, and the input datasets that
/// no stage of this run produces.
pub fn preflight(stages: &[&dyn Stage], cfg: &PipelineConfig, root: &Path, opts: &RunOptions) -> Result<()> {
    let shards = shard_count(cfg, opts);
    let selected = selected_shards(opts, shards);
    let mut produced: Vec<&str> = Vec::new();
    for stage in stages {
        stage.preflight(cfg).with_context(|| format!("stage {}", stage.name().as_str()))?;
        check_shard_count(*stage, root, shards, opts)?;
        for &name in stage.inputs(cfg) {
            if produced.contains(&name) {
                continue;
            }
            let m = input_manifest(*stage, root, name)?;
            for &shard in &selected {
                if m.part(shard, shards).is_none() {
                    bail!(
                        "stage {}: input dataset {} has no part {} (it has {} shards; run its stage with the same shard count first)",
                        stage.name().as_str(),
                        name,
                        part_name(shard, shards),
                        m.shards
                    );
                }
            }
        }
        produced.push(stage.output());
    }
    Ok(())
}

/// Runs one stage over the selected shards, after its preflight checks.
pub fn run_stage(stage: &dyn Stage, cfg: &PipelineConfig, root: &Path, opts: &RunOptions) -> Result<Vec<PartOutcome>> {
    preflight(&[stage], cfg, root, opts)?;
    run_stage_unchecked(stage, cfg, root, opts)
}

/// One stage, its preflight already done by the caller.
fn run_stage_unchecked(
    stage: &dyn Stage,
    cfg: &PipelineConfig,
    root: &Path,
    opts: &RunOptions,
) -> Result<Vec<PartOutcome>> {
    let shards = shard_count(cfg, opts);
    let selected = selected_shards(opts, shards);
    let out_dir = root.join(stage.output());
    let hash = config_hash(stage, cfg);
    let spec = dataset::spec(stage.output())?;
    let template = Manifest {
        dataset: stage.output().to_string(),
        stage: stage.name().as_str().to_string(),
        schema_version: spec.version,
        tool_version: env!("CARGO_PKG_VERSION").to_string(),
        shards,
        config: stage.config(cfg),
        inputs: stage.inputs(cfg).iter().map(|s| s.to_string()).collect(),
        parts: BTreeMap::new(),
    };
    let mut outcomes = Vec::new();
    for shard in selected {
        let mut inputs = Vec::new();
        let mut entries = Vec::new();
        let mut shas = Vec::new();
        for &name in stage.inputs(cfg) {
            let m = input_manifest(stage, root, name)?;
            let entry = m.part(shard, shards).ok_or_else(|| {
                anyhow!(
                    "stage {}: input dataset {} has no part {} (run its stage with the same shard count first)",
                    stage.name().as_str(),
                    name,
                    part_name(shard, shards)
                )
            })?;
            let path = part_path(root, name, shard, shards);
            if !path.exists() {
                bail!(
                    "stage {}: {} is listed in {}'s manifest but missing",
                    stage.name().as_str(),
                    path.display(),
                    name
                );
            }
            shas.push(format!("{name}={}", entry.info.sha256));
            entries.push((name, path.clone(), entry.clone()));
            inputs.push(path);
        }
        let fingerprint = input_fingerprint(&shas);
        let output = part_path(root, stage.output(), shard, shards);
        let label = format!("{} {}/{}", stage.name().as_str(), shard, shards);
        if !opts.force {
            if let Some(m) = Manifest::read_or_warn(&out_dir) {
                if let Some(e) = m.part(shard, shards) {
                    if e.config_hash == hash && e.input_fingerprint == fingerprint {
                        match integrity::check_part(&output, e, opts.verify) {
                            None => {
                                let checked = if opts.verify { ", sha256 verified" } else { "" };
                                tracing::info!("{label}: up to date, skipped ({} rows{checked})", e.info.rows);
                                outcomes.push(PartOutcome::Skipped);
                                continue;
                            }
                            Some(problem) => tracing::warn!("{label}: {}: {problem}; redoing it", output.display()),
                        }
                    }
                }
            }
        }
        // What the stage reads is what the manifests describe: a part damaged after it was
        // written stops the stage before any of it is consumed.
        let checked = std::time::Instant::now();
        for (name, path, entry) in &entries {
            integrity::check_input(path, name, entry)
                .with_context(|| format!("stage {} shard {shard}/{shards}", stage.name().as_str()))?;
        }
        if !entries.is_empty() {
            tracing::debug!("{label}: input sha256 checked in {:.2} s", checked.elapsed().as_secs_f64());
        }
        let started = std::time::Instant::now();
        let ctx = ShardContext { config: cfg, root, shard, shards, inputs, output: output.clone() };
        let out =
            stage.run_shard(&ctx).with_context(|| format!("stage {} shard {shard}/{shards}", stage.name().as_str()))?;
        tracing::info!(
            "{label}: wrote {} ({} row{}, {:.1} MiB) in {:.1} s",
            output.display(),
            out.info.rows,
            integrity::plural(out.info.rows),
            out.info.bytes as f64 / (1 << 20) as f64,
            started.elapsed().as_secs_f64()
        );
        let entry = PartEntry {
            shard,
            shards,
            config_hash: hash.clone(),
            input_fingerprint: fingerprint,
            info: out.info,
            stats: out.stats,
            device: out.device,
        };
        record_part(&out_dir, &template, part_name(shard, shards), entry)?;
        outcomes.push(PartOutcome::Written);
    }
    Ok(outcomes)
}

/// Runs the pipeline's stages in order, after checking what all of them need.
pub fn run_pipeline(
    cfg: &PipelineConfig,
    root: &Path,
    opts: &RunOptions,
) -> Result<Vec<(StageName, Vec<PartOutcome>)>> {
    let stages: Vec<&dyn Stage> = cfg.pipeline.stages.iter().map(|&n| crate::stages::stage(n)).collect();
    preflight(&stages, cfg, root, opts)?;
    let mut all = Vec::new();
    for (&name, stage) in cfg.pipeline.stages.iter().zip(stages) {
        all.push((name, run_stage_unchecked(stage, cfg, root, opts)?));
    }
    Ok(all)
}
