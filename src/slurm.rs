//! `unitedvln slurm`: a pipeline as a Slurm job array (one task per shard, all writing to
//! one output root) and a job that runs after every task succeeded (`afterok`): it verifies
//! the root (every part present, sizes and sha256) and, when asked, builds a release.
//!
//! A task that fails keeps the dependent job from running (`--kill-on-invalid-dep=yes`
//! cancels it rather than leaving it pending). Each shard logs to one file, appended by
//! every attempt, and a failed attempt ends its log with what failed and the command that
//! reruns it. Tasks stopped by scancel, a time limit or preemption (SIGTERM) remove their
//! temporaries, so a requeued or resubmitted task resumes after the parts already finished.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{anyhow, bail, Context, Result};

use crate::pipeline::PipelineConfig;

/// sbatch options given to both jobs (`--cpus-per-task` only to the array).
#[derive(Debug, Clone, Default)]
pub struct SbatchOptions {
    pub partition: Option<String>,
    pub time: Option<String>,
    pub cpus_per_task: Option<u32>,
    pub mem: Option<String>,
    pub account: Option<String>,
    pub qos: Option<String>,
    /// Further `#SBATCH` options, as `--name=value`.
    pub extra: Vec<String>,
    /// Let Slurm requeue preempted tasks or tasks of a failed node.
    pub requeue: bool,
}

/// The release the dependent job builds.
#[derive(Debug, Clone)]
pub struct ReleaseJob {
    pub out: PathBuf,
    pub name: String,
    pub version: String,
    pub licence: String,
    pub attribution: String,
    pub datasets: Vec<String>,
    pub tar: bool,
}

#[derive(Debug, Clone)]
pub struct SlurmPlan {
    pub pipeline: PathBuf,
    pub root: PathBuf,
    pub shards: u32,
    /// Array indices to run (shards); None: all.
    pub only: Option<Vec<u32>>,
    pub sbatch: SbatchOptions,
    pub release: Option<ReleaseJob>,
    /// Where the scripts and logs go.
    pub scripts: PathBuf,
    /// The unitedvln the jobs run.
    pub binary: PathBuf,
}

/// The scripts `write_scripts` wrote.
#[derive(Debug, Clone)]
pub struct Scripts {
    pub array: PathBuf,
    pub after: PathBuf,
    pub logs: PathBuf,
}

/// The shell's single-quoted form of a word.
fn quote(s: &str) -> String {
    if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "/._-+=:,@%".contains(c)) {
        return s.to_string();
    }
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Text that prints as itself inside a double-quoted shell word.
fn in_double_quotes(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('$', "\\$").replace('`', "\\`")
}

fn quote_path(p: &Path) -> String {
    quote(&p.display().to_string())
}

/// Absolute, without requiring the path to exist (the root may not yet).
fn absolute(p: &Path) -> Result<PathBuf> {
    if p.is_absolute() {
        return Ok(p.to_path_buf());
    }
    Ok(std::env::current_dir().context("reading the working directory")?.join(p))
}

/// `1,4-6` → [1, 4, 5, 6]; every index must be a shard of `shards`.
pub fn parse_indices(s: &str, shards: u32) -> Result<Vec<u32>> {
    let mut out = Vec::new();
    for item in s.split(',').map(str::trim).filter(|x| !x.is_empty()) {
        let (a, b) = match item.split_once('-') {
            Some((a, b)) => (a.trim(), b.trim()),
            None => (item, item),
        };
        let parse = |x: &str| x.parse::<u32>().map_err(|_| anyhow!("--only-shards: '{x}' is not a shard index"));
        let (a, b) = (parse(a)?, parse(b)?);
        if a > b || b >= shards {
            bail!("--only-shards: '{item}' is not within 0..{shards}");
        }
        out.extend(a..=b);
    }
    if out.is_empty() {
        bail!("--only-shards: name at least one shard, e.g. 1 or 0,3-5");
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// The `--array` value: ranges of consecutive indices.
fn array_spec(indices: &[u32]) -> String {
    let mut parts = Vec::new();
    let mut i = 0;
    while i < indices.len() {
        let mut j = i;
        while j + 1 < indices.len() && indices[j + 1] == indices[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { indices[i].to_string() } else { format!("{}-{}", indices[i], indices[j]) });
        i = j + 1;
    }
    parts.join(",")
}

/// A value that goes into an `#SBATCH` line: one word.
fn sbatch_value(option: &str, v: &str) -> Result<()> {
    if v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control()) {
        bail!("{option}: '{v}' must be one word (no spaces)");
    }
    Ok(())
}

impl SlurmPlan {
    fn check(&self) -> Result<()> {
        if self.shards == 0 {
            bail!("--shards must be at least 1");
        }
        let s = &self.sbatch;
        for (option, v) in [
            ("--partition", &s.partition),
            ("--time", &s.time),
            ("--mem", &s.mem),
            ("--account", &s.account),
            ("--qos", &s.qos),
        ] {
            if let Some(v) = v {
                sbatch_value(option, v)?;
            }
        }
        for x in &s.extra {
            sbatch_value("--sbatch-option", x)?;
            if !x.starts_with('-') {
                bail!("--sbatch-option: '{x}' is not an sbatch option (e.g. --constraint=avx512)");
            }
        }
        if s.cpus_per_task == Some(0) {
            bail!("--cpus-per-task must be at least 1");
        }
        Ok(())
    }

    /// `#SBATCH` lines both jobs share.
    fn common_lines(&self, out: &mut String) {
        let s = &self.sbatch;
        for (k, v) in [("partition", &s.partition), ("time", &s.time), ("account", &s.account), ("qos", &s.qos)] {
            if let Some(v) = v {
                let _ = writeln!(out, "#SBATCH --{k}={v}");
            }
        }
        if let Some(m) = &s.mem {
            let _ = writeln!(out, "#SBATCH --mem={m}");
        }
        for x in &s.extra {
            let _ = writeln!(out, "#SBATCH {x}");
        }
    }

    /// The command that resubmits some shards (what a failed task's log tells the user).
    fn resubmit_command(&self, shard_var: &str) -> String {
        let mut c = format!(
            "{} slurm {} --shards {} --out {} --scripts {} --only-shards {shard_var}",
            quote_path(&self.binary),
            quote_path(&self.pipeline),
            self.shards,
            quote_path(&self.root),
            quote_path(&self.scripts)
        );
        let s = &self.sbatch;
        for (k, v) in
            [("partition", &s.partition), ("time", &s.time), ("mem", &s.mem), ("account", &s.account), ("qos", &s.qos)]
        {
            if let Some(v) = v {
                let _ = write!(c, " --{k} {}", quote(v));
            }
        }
        if let Some(n) = s.cpus_per_task {
            let _ = write!(c, " --cpus-per-task {n}");
        }
        for x in &s.extra {
            let _ = write!(c, " --sbatch-option={}", quote(x));
        }
        if s.requeue {
            c.push_str(" --requeue");
        }
        if let Some(r) = &self.release {
            let _ = write!(
                c,
                " --release {} --name {} --version {} --licence {}",
                quote_path(&r.out),
                quote(&r.name),
                quote(&r.version),
                quote(&r.licence)
            );
            if !r.attribution.is_empty() {
                let _ = write!(c, " --attribution {}", quote(&r.attribution));
            }
            if !r.datasets.is_empty() {
                let _ = write!(c, " --datasets {}", quote(&r.datasets.join(",")));
            }
            if r.tar {
                c.push_str(" --tar");
            }
        }
        c.push_str(" --submit");
        c
    }

    fn array_script(&self, job_name: &str, logs: &Path) -> String {
        let indices: Vec<u32> = self.only.clone().unwrap_or_else(|| (0..self.shards).collect());
        let n = self.shards;
        let mut s = String::new();
        let _ = writeln!(s, "#!/bin/bash");
        let _ = writeln!(
            s,
            "# Written by `unitedvln slurm`: one array task per shard of {} into {}.",
            self.pipeline.display(),
            self.root.display()
        );
        let _ = writeln!(s, "# Submit: sbatch {}", quote_path(&self.scripts.join("shards.sbatch")));
        let _ = writeln!(s, "#SBATCH --job-name={job_name}");
        let _ = writeln!(s, "#SBATCH --array={}", array_spec(&indices));
        // One log per shard, appended by every attempt (requeue, resubmission).
        let _ = writeln!(s, "#SBATCH --output={}/shard-%a.log", logs.display());
        let _ = writeln!(s, "#SBATCH --open-mode=append");
        if let Some(c) = self.sbatch.cpus_per_task {
            let _ = writeln!(s, "#SBATCH --cpus-per-task={c}");
        }
        let _ = writeln!(s, "#SBATCH {}", if self.sbatch.requeue { "--requeue" } else { "--no-requeue" });
        self.common_lines(&mut s);
        let _ = writeln!(s, "set -u");
        let _ = writeln!(s, "shard=${{SLURM_ARRAY_TASK_ID:?submit this script with sbatch: it is an array job}}");
        let _ = writeln!(
            s,
            "echo \"unitedvln: shard $shard/{n}, job ${{SLURM_ARRAY_JOB_ID}}_$shard (restart ${{SLURM_RESTART_COUNT:-0}}) on $(hostname) at $(date -u +%Y-%m-%dT%H:%M:%SZ)\""
        );
        // The run goes to the background so that the script can pass on a SIGTERM sent to it
        // alone (`scancel --batch`); scancel, time limits and preemption signal the run too.
        // Either way the run removes its temporaries and exits 143, and the lines below say so.
        let _ = writeln!(s, "stopped=\"\"\npid=\"\"");
        let _ = writeln!(
            s,
            "trap 'stopped=\" (stopped by SIGTERM: scancel, time limit or preemption)\"; kill -TERM \"$pid\" 2>/dev/null' TERM"
        );
        let threads = self.sbatch.cpus_per_task.map(|c| format!(" --threads {c}")).unwrap_or_default();
        let _ = writeln!(
            s,
            "{} run {} --out {} --shard \"$shard/{n}\"{threads} &",
            quote_path(&self.binary),
            quote_path(&self.pipeline),
            quote_path(&self.root)
        );
        let _ = writeln!(s, "pid=$!\nwait \"$pid\"\nrc=$?");
        // When the signal reaches the run and the script together, bash may already have reaped
        // the run, and a second wait then says -1 (bash 5.2): wait again only while it is there.
        let _ =
            writeln!(s, "# A trapped signal ends the first wait early; the second one returns the run's own status.");
        let _ = writeln!(s, "if [ -n \"$stopped\" ] && kill -0 \"$pid\" 2>/dev/null; then wait \"$pid\"; rc=$?; fi");
        let _ = writeln!(s, "if [ \"$rc\" -ne 0 ]; then");
        let _ = writeln!(
            s,
            "    echo \"unitedvln: shard $shard/{n} FAILED with exit code $rc$stopped in job ${{SLURM_ARRAY_JOB_ID}}_$shard.\" >&2"
        );
        let _ = writeln!(
            s,
            "    echo \"  this log: {}/shard-$shard.log\" >&2",
            in_double_quotes(&logs.display().to_string())
        );
        let _ = writeln!(
            s,
            "    echo \"  what is missing: {}\" >&2",
            in_double_quotes(&format!("{} inspect {}", quote_path(&self.binary), quote_path(&self.root)))
        );
        // Inside double quotes: only $shard may expand.
        let rerun = in_double_quotes(&self.resubmit_command("SHARD_INDEX")).replace("SHARD_INDEX", "$shard");
        let _ = writeln!(s, "    echo \"  rerun this shard: {rerun}\" >&2");
        let _ = writeln!(s, "fi");
        let _ = writeln!(s, "exit \"$rc\"");
        s
    }

    fn after_script(&self, job_name: &str, logs: &Path) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "#!/bin/bash");
        let what =
            if self.release.is_some() { "verifies the root and builds the release" } else { "verifies the root" };
        let _ = writeln!(s, "# Written by `unitedvln slurm`: runs after every shard succeeded and {what}.");
        let _ = writeln!(
            s,
            "# Submit: sbatch --dependency=afterok:ARRAY_JOB_ID --kill-on-invalid-dep=yes {}",
            quote_path(&self.scripts.join("after.sbatch"))
        );
        let _ = writeln!(s, "#SBATCH --job-name={job_name}-check");
        let _ = writeln!(s, "#SBATCH --output={}/after.log", logs.display());
        let _ = writeln!(s, "#SBATCH --open-mode=append");
        // A failed task never satisfies afterok: cancel this job instead of leaving it pending.
        let _ = writeln!(s, "#SBATCH --kill-on-invalid-dep=yes");
        self.common_lines(&mut s);
        let _ = writeln!(s, "set -euo pipefail");
        let _ = writeln!(
            s,
            "echo \"unitedvln: checking {} in job $SLURM_JOB_ID on $(hostname) at $(date -u +%Y-%m-%dT%H:%M:%SZ)\"",
            in_double_quotes(&self.root.display().to_string())
        );
        let bin = quote_path(&self.binary);
        let root = quote_path(&self.root);
        match &self.release {
            Some(r) => {
                let datasets = if r.datasets.is_empty() {
                    String::new()
                } else {
                    format!(" {}", r.datasets.iter().map(|d| quote(d)).collect::<Vec<_>>().join(" "))
                };
                let _ = writeln!(s, "{bin} verify {root}{datasets}");
                let mut cmd = format!(
                    "{bin} release {root} --pipeline {} --name {} --version {} --out {} --licence {}",
                    quote_path(&self.pipeline),
                    quote(&r.name),
                    quote(&r.version),
                    quote_path(&r.out),
                    quote(&r.licence)
                );
                if !r.attribution.is_empty() {
                    let _ = write!(cmd, " --attribution {}", quote(&r.attribution));
                }
                if !r.datasets.is_empty() {
                    let _ = write!(cmd, " --datasets {}", quote(&r.datasets.join(",")));
                }
                if r.tar {
                    cmd.push_str(" --tar");
                }
                let _ = writeln!(s, "{cmd}");
                let _ = writeln!(s, "{bin} verify {}", quote_path(&r.out));
            }
            None => {
                let _ = writeln!(s, "{bin} verify {root}");
                let _ = writeln!(s, "{bin} inspect {root}");
            }
        }
        s
    }

    /// Writes `shards.sbatch` and `after.sbatch` (and the log directory) under `scripts`.
    pub fn write_scripts(&self) -> Result<Scripts> {
        self.check()?;
        let mut cfg = PipelineConfig::load(&self.pipeline)?;
        // What would make every task fail is refused now: a bad setting, missing weights, a
        // root written with another shard count. Not a missing GPU: the tasks' nodes have
        // theirs, the machine that submits them often has none.
        cfg.render.device = crate::gpu::DeviceChoice::Auto;
        cfg.encoder.device = crate::gpu::DeviceChoice::Auto;
        let opts = crate::pipeline::RunOptions { shard: Some((0, self.shards)), ..Default::default() };
        let stages: Vec<&dyn crate::pipeline::Stage> =
            cfg.pipeline.stages.iter().map(|&n| crate::stages::stage(n)).collect();
        crate::pipeline::preflight(&stages, &cfg, &self.root, &opts)?;
        let logs = self.scripts.join("logs");
        std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
        let job_name: String = format!("unitedvln-{}", cfg.pipeline.name)
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' })
            .collect();
        let scripts =
            Scripts { array: self.scripts.join("shards.sbatch"), after: self.scripts.join("after.sbatch"), logs };
        crate::dataset::write_atomic(&scripts.array, self.array_script(&job_name, &scripts.logs).as_bytes())?;
        crate::dataset::write_atomic(&scripts.after, self.after_script(&job_name, &scripts.logs).as_bytes())?;
        Ok(scripts)
    }
}

impl SlurmPlan {
    /// Makes the paths the jobs see absolute (jobs start in another working directory).
    pub fn absolute(mut self) -> Result<SlurmPlan> {
        self.pipeline = absolute(&self.pipeline)?;
        self.root = absolute(&self.root)?;
        self.scripts = absolute(&self.scripts)?;
        self.binary = absolute(&self.binary)?;
        if let Some(r) = &mut self.release {
            r.out = absolute(&r.out)?;
        }
        Ok(self)
    }
}

/// Runs `sbatch --parsable` and returns the job id.
fn sbatch(args: &[String]) -> Result<String> {
    let out = Command::new("sbatch")
        .arg("--parsable")
        .args(args)
        .output()
        .map_err(|e| anyhow!("running sbatch: {e} (is Slurm's client installed and on PATH?)"))?;
    if !out.status.success() {
        bail!("sbatch {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    // `--parsable` prints `id` or `id;cluster`.
    let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let id = text.split(';').next().unwrap_or_default().to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!("sbatch printed '{text}', not a job id");
    }
    Ok(id)
}

/// Submits the array and, depending on it, the check/release job; returns their ids.
pub fn submit(scripts: &Scripts) -> Result<(String, String)> {
    let array = sbatch(&[scripts.array.display().to_string()])?;
    let after = sbatch(&[
        format!("--dependency=afterok:{array}"),
        "--kill-on-invalid-dep=yes".to_string(),
        scripts.after.display().to_string(),
    ])
    .with_context(|| {
        format!("the array job {array} is submitted; cancel it with `scancel {array}` or submit the check job by hand")
    })?;
    Ok((array, after))
}

/// What to tell the user after writing (and maybe submitting) the scripts.
pub fn describe(plan: &SlurmPlan, scripts: &Scripts, ids: Option<&(String, String)>) -> String {
    let mut s = String::new();
    let indices = plan.only.clone().unwrap_or_else(|| (0..plan.shards).collect());
    let tasks = match indices.len() {
        1 => format!("1 task (shard {} of {})", indices[0], plan.shards),
        n => format!("{n} tasks (shards {} of {})", array_spec(&indices), plan.shards),
    };
    let after = match &plan.release {
        Some(r) => format!("verifies {} and releases it to {}", plan.root.display(), r.out.display()),
        None => format!("verifies {}", plan.root.display()),
    };
    match ids {
        Some((array, check)) => {
            let _ = writeln!(s, "array job {array}: {tasks}, logs {}/shard-<i>.log", scripts.logs.display());
            let _ = writeln!(
                s,
                "check job {check}: after every task succeeded, {after}; log {}/after.log",
                scripts.logs.display()
            );
            let _ = writeln!(s, "watch them: squeue -j {array},{check}");
            let _ = writeln!(
                s,
                "if a task fails, the check job is cancelled; the task's log ends with why and the command that reruns it, \
                 and `unitedvln inspect {}` names the missing parts",
                plan.root.display()
            );
        }
        None => {
            let _ =
                writeln!(s, "wrote {} ({tasks}) and {} ({after})", scripts.array.display(), scripts.after.display());
            let _ = writeln!(s, "submit them (or pass --submit):");
            let _ = writeln!(s, "  array=$(sbatch --parsable {})", quote_path(&scripts.array));
            let _ = writeln!(
                s,
                "  sbatch --dependency=afterok:$array --kill-on-invalid-dep=yes {}",
                quote_path(&scripts.after)
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_specs() {
        assert_eq!(array_spec(&[0, 1, 2]), "0-2");
        assert_eq!(array_spec(&[1]), "1");
        assert_eq!(array_spec(&[0, 2, 3, 4, 7]), "0,2-4,7");
        assert_eq!(parse_indices("4-6,1, 5", 8).unwrap(), [1, 4, 5, 6]);
        assert!(parse_indices("3", 3).is_err());
        assert!(parse_indices("2-1", 3).is_err());
        assert!(parse_indices("x", 3).is_err());
    }

    #[test]
    fn quoting() {
        assert_eq!(quote("/a/b.toml"), "/a/b.toml");
        assert_eq!(quote("CC BY 4.0"), "'CC BY 4.0'");
        assert_eq!(quote("it's"), r"'it'\''s'");
    }
}
