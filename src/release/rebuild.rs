//! `unitedvln verify RELEASE --rebuild`: reruns the release's pipeline file into a scratch
//! root, with each dataset's shard count, and compares every part's sha256 with the release.
//! Datasets the release marks machine-dependent (CLIP features, GPU renders) may differ on
//! other hardware: their differences are reported but do not fail the check; any other
//! difference does.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::manifest::*;
use crate::dataset;
use crate::pipeline::{self, PipelineConfig, RunOptions};

/// Where a rebuild writes, and whether it keeps it.
pub struct RebuildOptions {
    /// The scratch root (default: a new directory under the system's temporary directory).
    pub scratch: Option<PathBuf>,
    pub keep_scratch: bool,
}

/// Removes the scratch root on drop unless asked to keep it.
struct Scratch {
    dir: PathBuf,
    keep: bool,
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The weights a stage manifest records must be the ones the pipeline resolves to here:
/// otherwise the rebuild would run for minutes and then differ everywhere.
fn check_weights(m: &ReleaseManifest, cfg: &PipelineConfig) -> Result<()> {
    for w in &m.weights {
        let Some(recorded) = w.weights.get("sha256").and_then(|s| s.as_str()) else { continue };
        let here = cfg.encoder.resolved_weights()?.describe()?;
        let sha = here.get("sha256").and_then(|s| s.as_str()).unwrap_or("(none: random weights)");
        if sha != recorded {
            let path = here.get("path").and_then(|p| p.as_str()).unwrap_or("the pipeline's encoder.weights");
            bail!(
                "{} were computed with weights of sha256 {recorded}; here the pipeline loads {path} (sha256 {sha}). \
                 Set UNITEDVLN_CLIP_WEIGHTS to the file with that sha256",
                w.datasets.join(", ")
            );
        }
    }
    Ok(())
}

/// Reruns the recorded pipeline and compares bytes; the report text and whether it passed.
pub fn rebuild(dir: &Path, opts: &RebuildOptions) -> Result<(String, bool)> {
    let m = ReleaseManifest::read(dir)?;
    let text = std::fs::read_to_string(dir.join(PIPELINE_FILE))
        .with_context(|| format!("reading {}", dir.join(PIPELINE_FILE).display()))?;
    let mut cfg = PipelineConfig::parse(&text, &dir.join(PIPELINE_FILE).display().to_string())?;
    for (name, d) in &m.datasets {
        let stage = cfg.pipeline.stages.iter().find(|s| s.as_str() == d.stage);
        if stage.is_none() {
            bail!("{name}: its stage {} is not in {PIPELINE_FILE}, so it cannot be rebuilt", d.stage);
        }
    }
    check_weights(&m, &cfg)?;
    let mut out = String::new();
    let here = ToolRecord::this_build();
    if here != m.tool {
        writeln!(
            out,
            "note: the release was made by {}, this is {}: a difference may come from the tool",
            m.tool.describe(),
            here.describe()
        )?;
    }
    let scratch = match &opts.scratch {
        Some(p) => {
            if p.exists() && std::fs::read_dir(p)?.next().is_some() {
                bail!("--scratch {}: not empty (a rebuild needs an empty root)", p.display());
            }
            p.clone()
        }
        None => {
            std::env::temp_dir().join(format!("unitedvln-rebuild-{}-{}", m.name.replace('/', "_"), std::process::id()))
        }
    };
    std::fs::create_dir_all(&scratch).with_context(|| format!("creating {}", scratch.display()))?;
    let scratch = Scratch { dir: scratch, keep: opts.keep_scratch };

    // Each shard count the release uses is one run (a root holds one count per dataset).
    let mut counts: BTreeMap<u32, Vec<&String>> = BTreeMap::new();
    for (name, d) in &m.datasets {
        counts.entry(d.shards).or_default().push(name);
    }
    let started = std::time::Instant::now();
    let mut roots = BTreeMap::new();
    for (&shards, names) in &counts {
        let root = if counts.len() == 1 { scratch.dir.clone() } else { scratch.dir.join(format!("shards-{shards}")) };
        cfg.pipeline.shards = shards as i64;
        tracing::info!(
            "rebuilding {} ({shards} shards) into {}",
            names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            root.display()
        );
        pipeline::run_pipeline(&cfg, &root, &RunOptions::default())
            .with_context(|| format!("rerunning {}", dir.join(PIPELINE_FILE).display()))?;
        roots.insert(shards, root);
    }

    let (mut failed, mut expected_differences) = (0usize, 0usize);
    for (name, d) in &m.datasets {
        let root = &roots[&d.shards];
        let mut differ = Vec::new();
        for (part, pr) in &d.parts {
            let p = root.join(name).join(part);
            match dataset::io::sha256_file(&p) {
                Ok(sha) if sha == pr.sha256 => {}
                Ok(sha) => differ.push(format!("{part}: sha256 {sha}, the release has {}", pr.sha256)),
                Err(_) => differ.push(format!("{part}: the rebuild did not write it")),
            }
        }
        if differ.is_empty() {
            writeln!(
                out,
                "{name}: identical ({} part{}, the same bytes as the release)",
                d.parts.len(),
                crate::pipeline::integrity::plural(d.parts.len() as u64)
            )?;
            continue;
        }
        match &d.machine_dependent {
            Some(why) => {
                expected_differences += 1;
                writeln!(
                    out,
                    "{name}: {} of {} parts differ; expected on other hardware: {why}",
                    differ.len(),
                    d.parts.len()
                )?;
            }
            None => {
                failed += 1;
                writeln!(out, "{name}: {} of {} parts DIFFER from the release", differ.len(), d.parts.len())?;
            }
        }
        for line in differ {
            writeln!(out, "  {line}")?;
        }
    }
    let kept = if opts.keep_scratch { format!(" (kept in {})", scratch.dir.display()) } else { String::new() };
    if failed == 0 {
        let also = match expected_differences {
            0 => String::new(),
            n => format!("; {n} machine-dependent dataset{} differ (see above)", if n == 1 { "" } else { "s" }),
        };
        writeln!(
            out,
            "rebuilt release {} {} in {:.1} s{kept}: every machine-independent dataset is byte-identical{also}",
            m.name,
            m.version,
            started.elapsed().as_secs_f64()
        )?;
    } else {
        writeln!(
            out,
            "rebuilt release {} {} in {:.1} s{kept}: {failed} dataset{} differ from the release",
            m.name,
            m.version,
            started.elapsed().as_secs_f64(),
            if failed == 1 { "" } else { "s" }
        )?;
    }
    Ok((out, failed == 0))
}
