//! Against a real Slurm (CI starts one with tools/slurm_local.sh): the tiny pipeline as an
//! array of 3 tasks plus the release job gives the bytes of a single-process run; a task
//! cancelled mid-way keeps the release job from running, says in its log what failed and how
//! to rerun it, and the command it gives finishes the root to the same bytes.
//!
//! Without a Slurm cluster (a developer's machine) the test skips with one line saying what
//! to install, unless UNITEDVLN_REQUIRE_SLURM=1 — which .ci/run sets after starting the
//! cluster — makes that a failure.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use unitedvln::pipeline::manifest::Manifest;

/// `sinfo`'s answer, or why there is none. It is given 5 s: without a configuration file
/// sinfo retries for a minute, and without a controller it waits for its message timeout.
fn probe_cluster() -> Result<(), String> {
    use std::process::Stdio;
    let mut child = Command::new("sinfo")
        .args(["-h", "-o", "%a"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("no sinfo: {e}"))?;
    let started = Instant::now();
    while child.try_wait().map_err(|e| e.to_string())?.is_none() {
        if started.elapsed() > Duration::from_secs(5) {
            let _ = child.kill();
            let _ = child.wait();
            return Err("sinfo did not answer within 5 s".into());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = child.wait_with_output().map_err(|e| e.to_string())?;
    if o.status.success() && String::from_utf8_lossy(&o.stdout).contains("up") {
        return Ok(());
    }
    let stderr = String::from_utf8_lossy(&o.stderr);
    Err(format!("sinfo: {}", stderr.lines().next().unwrap_or("no partition is up").trim()))
}

fn skip_slurm_tests() -> bool {
    let Err(problem) = probe_cluster() else { return false };
    if std::env::var("UNITEDVLN_REQUIRE_SLURM").is_ok_and(|v| v == "1") {
        panic!("UNITEDVLN_REQUIRE_SLURM=1 but no Slurm cluster answers: {problem}");
    }
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "Slurm tests skipped: no Slurm cluster answers ({problem}). As root, `tools/slurm_local.sh start` installs Debian's munge, slurmctld, slurmd and slurm-client and starts one on localhost; UNITEDVLN_REQUIRE_SLURM=1 makes this a failure"
    );
    true
}

fn run(args: &[&str]) -> String {
    let out = common::unitedvln(args);
    common::ok(&out);
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// The job ids `unitedvln slurm --submit` printed: (array, check).
fn job_ids(stdout: &str) -> (String, String) {
    let id = |prefix: &str| {
        stdout
            .lines()
            .find_map(|l| l.strip_prefix(prefix).and_then(|r| r.split(':').next()).map(str::to_string))
            .unwrap_or_else(|| panic!("no '{prefix}' line in: {stdout}"))
    };
    (id("array job "), id("check job "))
}

const FINAL: [&str; 9] =
    ["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "PREEMPTED", "OUT_OF_MEMORY", "BOOT_FAIL", "DEADLINE"];

/// Every job and array task of `ids` with its state, once none is pending or running.
fn wait_for_jobs(ids: &[&str], timeout: Duration) -> BTreeMap<String, String> {
    let started = Instant::now();
    loop {
        let out =
            Command::new("squeue").args(["-h", "-t", "all", "-j", &ids.join(","), "-o", "%i %T"]).output().unwrap();
        assert!(out.status.success(), "squeue: {}", String::from_utf8_lossy(&out.stderr));
        let states: BTreeMap<String, String> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| l.split_once(' ').map(|(i, s)| (i.to_string(), s.trim().to_string())))
            .collect();
        if !states.is_empty() && states.values().all(|s| FINAL.contains(&s.as_str())) {
            return states;
        }
        assert!(started.elapsed() < timeout, "jobs {ids:?} still not finished after {timeout:?}: {states:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Every file of the datasets under a root (parts and manifests, not locks, scripts or logs).
fn dataset_files(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for dir in unitedvln::inspect::dataset_dirs(root).unwrap() {
        let name = dir.file_name().unwrap().to_string_lossy().to_string();
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let file = p.file_name().unwrap().to_string_lossy().to_string();
            if file.starts_with('.') {
                continue;
            }
            out.push((format!("{name}/{file}"), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

fn assert_same_bytes(reference: &[(String, Vec<u8>)], root: &Path) {
    let got = dataset_files(root);
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(reference), "{}", root.display());
    for (a, b) in got.iter().zip(reference) {
        assert!(a.1 == b.1, "{}/{} differs from the single-process run", root.display(), a.0);
    }
}

fn submit(pipeline: &Path, root: &Path, release: &Path) -> (String, String) {
    let out = run(&[
        "slurm",
        pipeline.to_str().unwrap(),
        "--shards",
        "3",
        "--out",
        root.to_str().unwrap(),
        "--cpus-per-task",
        "1",
        "--time",
        "00:10:00",
        "--release",
        release.to_str().unwrap(),
        "--name",
        "tiny-slurm",
        "--version",
        "1",
        "--licence",
        "CC0-1.0",
        "--submit",
    ]);
    job_ids(&out)
}

/// Starts a submission and cancels the task of shard 1 once its first stages are written.
/// Returns false when the task finished before the cancel reached it (the race is lost).
fn cancel_midway(pipeline: &Path, root: &Path, release: &Path) -> (String, String, bool) {
    let (array, check) = submit(pipeline, root, release);
    let started = Instant::now();
    // Shard 1's point cloud is written: the stages after it (encode ... targets) are not.
    while Manifest::read(&root.join("point_cloud"))
        .ok()
        .flatten()
        .is_none_or(|m| !m.parts.contains_key("part-00001-of-00003.parquet"))
    {
        assert!(started.elapsed() < Duration::from_secs(120), "shard 1 never wrote its point cloud");
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = Command::new("scancel").arg(format!("{array}_1")).status().unwrap();
    assert!(st.success());
    let states = wait_for_jobs(&[&array, &check], Duration::from_secs(120));
    let cancelled = states.get(&format!("{array}_1")).map(String::as_str) == Some("CANCELLED");
    (array, check, cancelled)
}

#[test]
fn an_array_and_its_release_job_match_a_single_process_run_even_after_a_cancelled_task() {
    if skip_slurm_tests() {
        return;
    }
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    // 4 episodes over 3 shards: 1, 1 and 2 of them.
    let cfg = common::TINY
        .replace("episodes_per_scene = 1", "episodes_per_scene = 4")
        .replace("max_steps = 6", "max_steps = 4")
        .replace("shards = 1", "shards = 3");
    let p = common::write_pipeline(dir.path(), "tiny3.toml", &cfg);
    let reference_root = dir.path().join("single");
    run(&["run", p.to_str().unwrap(), "--out", reference_root.to_str().unwrap()]);
    let reference = dataset_files(&reference_root);
    assert_eq!(reference.iter().filter(|f| f.0.starts_with("trajectories/part-")).count(), 3);

    // Three tasks and the release job, as submitted by `unitedvln slurm --submit`.
    let root = dir.path().join("cluster");
    let rel = dir.path().join("release");
    let (array, check) = submit(&p, &root, &rel);
    let states = wait_for_jobs(&[&array, &check], Duration::from_secs(180));
    assert_eq!(states.len(), 4, "{states:?}");
    assert!(states.values().all(|s| s == "COMPLETED"), "{states:?}");
    assert_same_bytes(&reference, &root);
    for i in 0..3 {
        let log = std::fs::read_to_string(root.join(format!("_slurm/logs/shard-{i}.log"))).unwrap();
        assert!(log.contains(&format!("shard {i}/3")) && !log.contains("FAILED"), "{log}");
    }
    run(&["verify", rel.to_str().unwrap()]);
    for (file, bytes) in reference.iter().filter(|f| f.0.contains("/part-")) {
        assert!(std::fs::read(rel.join(file)).unwrap() == *bytes, "release {file} differs from the single-process run");
    }
    let after = std::fs::read_to_string(root.join("_slurm/logs/after.log")).unwrap();
    assert!(after.contains("verified release tiny-slurm 1"), "{after}");
    eprintln!("slurm: array of 3 and release job in {:.1} s", started.elapsed().as_secs_f64());

    // Shard 1 cancelled mid-way: the release job is cancelled, never run. The task can finish
    // before the cancel reaches it (it is a few seconds long); then the round is tried again.
    let mut attempt = 0;
    let (root, rel, array, check) = loop {
        attempt += 1;
        let root = dir.path().join(format!("cancelled-{attempt}"));
        let rel = dir.path().join(format!("release-{attempt}"));
        let (array, check, cancelled) = cancel_midway(&p, &root, &rel);
        if cancelled {
            break (root, rel, array, check);
        }
        assert!(attempt < 3, "shard 1 finished before scancel reached it, {attempt} times");
    };
    let states = wait_for_jobs(&[&array, &check], Duration::from_secs(10));
    assert_eq!(states[&check], "CANCELLED", "{states:?}");
    assert!(!rel.exists() && !root.join("_slurm/logs/after.log").exists(), "the release job ran");
    assert_eq!(states[&format!("{array}_0")], "COMPLETED");
    assert_eq!(states[&format!("{array}_2")], "COMPLETED");
    let log = std::fs::read_to_string(root.join("_slurm/logs/shard-1.log")).unwrap();
    assert!(log.contains("shard 1/3 FAILED with exit code 143 (stopped by SIGTERM"), "{log}");
    assert!(log.contains("this log: ") && log.contains("what is missing: "), "{log}");
    let inspect = run(&["inspect", root.to_str().unwrap()]);
    assert!(inspect.contains("INCOMPLETE: 1 of 3 parts missing (part-00001-of-00003.parquet)"), "{inspect}");
    // SIGTERM removed the part being written: no temporaries are left.
    for d in unitedvln::inspect::dataset_dirs(&root).unwrap() {
        assert!(unitedvln::dataset::temporary::list(&d).is_empty(), "temporaries left in {}", d.display());
    }

    // The command the log gives resubmits shard 1 and the release job.
    let rerun =
        log.lines().find_map(|l| l.trim().strip_prefix("rerun this shard: ")).expect("a rerun line").to_string();
    assert!(rerun.contains("--only-shards 1") && rerun.contains("--submit"), "{rerun}");
    let out = Command::new("bash").args(["-c", &rerun]).env("RUST_LOG", "info").output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{rerun}: {}", String::from_utf8_lossy(&out.stderr));
    let (array, check) = job_ids(&stdout);
    let states = wait_for_jobs(&[&array, &check], Duration::from_secs(120));
    assert_eq!(states.len(), 2, "one task and the release job: {states:?}");
    assert!(states.values().all(|s| s == "COMPLETED"), "{states:?}");
    assert_same_bytes(&reference, &root);
    run(&["verify", rel.to_str().unwrap()]);
    eprintln!("slurm: whole test in {:.1} s", started.elapsed().as_secs_f64());
}
