//! Nothing lost silently: a shard-count change is refused, completeness and checksums are
//! checked (`verify`, `run --verify`, the input check of every stage), killed runs leave no
//! temporaries behind that outlive them, SIGTERM/SIGINT clean up and exit non-zero, kills at
//! random moments resume to the same bytes, and configuration errors stop a run before its
//! first stage writes anything.

mod common;

use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use unitedvln::pipeline::manifest::Manifest;

fn run(args: &[&str]) -> String {
    common::ok(&common::unitedvln(args))
}

fn fails(args: &[&str]) -> String {
    let out = common::unitedvln(args);
    assert!(!out.status.success(), "expected a failure: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout)
}

/// The tiny pipeline with two episodes over `shards` shards.
fn pipeline(dir: &Path, shards: u32) -> PathBuf {
    let cfg = common::TINY
        .replace("episodes_per_scene = 1", "episodes_per_scene = 2")
        .replace("shards = 1", &format!("shards = {shards}"));
    common::write_pipeline(dir, &format!("tiny{shards}.toml"), &cfg)
}

/// The dataset files of a root (no lock files), with their bytes.
fn files(root: &Path) -> Vec<(String, Vec<u8>)> {
    common::snapshot(root).into_iter().filter(|f| !f.0.ends_with(".manifest.lock")).map(|f| (f.0, f.1)).collect()
}

/// Temporary files under a root, by name only: safe while a run renames files under it.
fn temporaries(root: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let Ok(dirs) = std::fs::read_dir(root) else { return out };
    for d in dirs.flatten() {
        let Ok(entries) = std::fs::read_dir(d.path()) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.ends_with(".tmp") {
                out.push(format!("{}/{name}", d.file_name().to_string_lossy()));
            }
        }
    }
    out.sort();
    out
}

fn assert_same(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)]) {
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b));
    for (x, y) in a.iter().zip(b) {
        assert!(x.1 == y.1, "{} differs", x.0);
    }
}

#[test]
fn a_shard_count_change_is_refused_and_deletes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), 2);
    let (p, out) = (p.to_str().unwrap(), dir.path().join("out"));
    let o = out.to_str().unwrap();
    run(&["run", p, "--out", o]);
    let before = files(&out);

    let err = fails(&["run", p, "--out", o, "--shard", "2/3"]);
    assert!(err.contains("2 shards") && err.contains("--force") && err.contains("another --out"), "{err}");
    assert_same(&before, &files(&out));
    let p3 = pipeline(dir.path(), 3);
    let err = fails(&["run", p3.to_str().unwrap(), "--out", o]);
    assert!(err.contains("asks for 3"), "{err}");
    assert_same(&before, &files(&out));

    let text = String::from_utf8_lossy(&common::unitedvln(&["inspect", o]).stdout).to_string();
    assert_eq!(text.matches("parts: complete (2 of 2 parts)").count(), 9, "{text}");

    // Asked for: --force rebuilds with 3 shards. One shard of three is then incomplete, and
    // inspect and report say so.
    run(&["run", p, "--out", o, "--shard", "2/3", "--force"]);
    let traj: Vec<String> = unitedvln::inspect::parts(&out.join("trajectories"))
        .unwrap()
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
        .collect();
    assert_eq!(traj, ["part-00002-of-00003.parquet"]);
    let text = String::from_utf8_lossy(&common::unitedvln(&["inspect", &format!("{o}/quality")]).stdout).to_string();
    assert!(
        text.contains("INCOMPLETE: 2 of 3 parts missing (part-00000-of-00003.parquet, part-00001-of-00003.parquet)"),
        "{text}"
    );
    let err = fails(&["report", o]);
    assert!(err.contains("INCOMPLETE") && err.contains("--allow-incomplete"), "{err}");
    let ok = common::unitedvln(&["report", o, "--allow-incomplete"]);
    common::ok(&ok);
    assert!(String::from_utf8_lossy(&ok.stdout).contains("All views"));
    // The other two shards complete it, and the report runs.
    for i in 0..2 {
        run(&["run", p, "--out", o, "--shard", &format!("{i}/3")]);
    }
    common::ok(&common::unitedvln(&["report", o]));
    let (text, ok) = unitedvln::pipeline::integrity::verify(&out, &[]).unwrap();
    assert!(ok, "{text}");
}

/// Overwrites 64 bytes in the middle of a file, keeping its size.
fn damage(path: &Path) {
    let len = std::fs::metadata(path).unwrap().len();
    let mut f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.seek(SeekFrom::Start(len / 2)).unwrap();
    f.write_all(&[0xA5; 64]).unwrap();
}

#[test]
fn same_size_corruption_is_found_and_never_consumed() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let (p, out) = (p.to_str().unwrap(), dir.path().join("out"));
    let o = out.to_str().unwrap();
    run(&["run", p, "--out", o]);
    let clean = files(&out);
    let part = out.join("point_cloud/part-00000-of-00001.parquet");
    damage(&part);

    let report = fails(&["verify", o]);
    assert!(
        report.contains("point_cloud: 1 problem") && report.contains("part-00000-of-00001.parquet: sha256"),
        "{report}"
    );
    assert!(report.contains("trajectories: ok"), "{report}");
    let one = fails(&["verify", o, "point_cloud"]);
    assert!(one.contains("point_cloud: 1 problem") && !one.contains("trajectories"), "{one}");
    let inspect = String::from_utf8_lossy(&common::unitedvln(&["inspect", part.to_str().unwrap()]).stdout).to_string();
    assert!(inspect.contains("DAMAGED"), "{inspect}");

    // A stage that reads the damaged part refuses it, naming the file, and writes nothing.
    let primitives = std::fs::read(out.join("primitives/part-00000-of-00001.parquet")).unwrap();
    let err = fails(&["stq", p, "--out", o, "--force"]);
    assert!(err.contains("point_cloud/part-00000-of-00001.parquet") && err.contains("sha256"), "{err}");
    assert_eq!(std::fs::read(out.join("primitives/part-00000-of-00001.parquet")).unwrap(), primitives);

    // A plain run skips on sizes; --verify finds the damage and redoes the part, and the
    // root is byte-identical to the clean one again.
    let log = run(&["run", p, "--out", o, "--verify"]);
    assert!(log.contains("differs from the manifest") && log.contains("redoing it"), "{log}");
    assert_eq!(log.matches(": wrote ").count(), 1, "only the damaged part is redone: {log}");
    assert_same(&clean, &files(&out));
    let (text, ok) = unitedvln::pipeline::integrity::verify(&out, &[]).unwrap();
    assert!(ok, "{text}");

    // A manifest whose sha256 is zeros is not a valid record of the file.
    let mpath = Manifest::path(&out.join("episodes"));
    let text = std::fs::read_to_string(&mpath).unwrap();
    let m = Manifest::read(&out.join("episodes")).unwrap().unwrap();
    let sha = &m.part(0, 1).unwrap().info.sha256;
    std::fs::write(&mpath, text.replace(sha.as_str(), &"0".repeat(64))).unwrap();
    let report = fails(&["verify", o, "episodes"]);
    assert!(report.contains("differs from the manifest's 0000"), "{report}");
    let err = fails(&["simulate", p, "--out", o, "--force"]);
    assert!(err.contains("episodes/part-00000-of-00001.parquet") && err.contains("sha256"), "{err}");
}

fn dead_pid() -> u32 {
    let mut c = Command::new("true").spawn().unwrap();
    let pid = c.id();
    c.wait().unwrap();
    pid
}

#[test]
fn stale_temporaries_are_removed_and_live_ones_kept() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let (p, out) = (p.to_str().unwrap(), dir.path().join("out"));
    let o = out.to_str().unwrap();
    run(&["run", p, "--out", o]);
    let host = unitedvln::dataset::temporary::host();
    let pc = out.join("point_cloud");
    let name = ".part-00000-of-00001.parquet";
    let dead = pc.join(format!("{name}.{host}.{}.tmp", dead_pid()));
    let legacy = pc.join(format!("{name}.{}.tmp", dead_pid()));
    let live = pc.join(format!("{name}.{host}.{}.tmp", std::process::id()));
    let foreign_old = pc.join(format!("{name}.other-node.7.tmp"));
    let foreign_new = pc.join(format!("{name}.other-node.8.tmp"));
    let other_part = pc.join(format!(".part-00000-of-00002.parquet.{host}.{}.tmp", dead_pid()));
    for f in [&dead, &legacy, &live, &foreign_old, &foreign_new, &other_part] {
        std::fs::write(f, b"half a part").unwrap();
    }
    let old = std::time::SystemTime::now() - Duration::from_secs(7 * 3600);
    std::fs::File::options().write(true).open(&foreign_old).unwrap().set_modified(old).unwrap();
    let text = String::from_utf8_lossy(&common::unitedvln(&["inspect", pc.to_str().unwrap()]).stdout).to_string();
    assert!(text.contains("temporaries: 6 (4 stale"), "{text}");

    let log = run(&["project", p, "--out", o, "--force"]);
    assert!(!dead.exists() && !legacy.exists() && !foreign_old.exists(), "stale temporaries removed: {log}");
    assert!(live.exists() && foreign_new.exists(), "temporaries of running writers are kept");
    assert!(other_part.exists(), "only the temporaries of the part being written are touched");
    assert!(log.contains("removed stale temporary"), "{log}");
}

/// Starts a run in the background (logs to a file, so a full pipe never blocks it).
fn spawn_run(p: &str, o: &str, log: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_unitedvln"))
        .args(["run", p, "--out", o])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).unwrap())
        .spawn()
        .unwrap()
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: sends a signal to a child process this test started.
    assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
}

/// A pipeline slow enough to be caught mid-write: more episodes and steps at 48².
fn slow_pipeline(dir: &Path) -> PathBuf {
    let cfg = common::TINY
        .replace("episodes_per_scene = 1", "episodes_per_scene = 3")
        .replace("width = 32", "width = 48")
        .replace("height = 32", "height = 48");
    common::write_pipeline(dir, "slow.toml", &cfg)
}

#[test]
fn sigterm_and_sigint_remove_the_pending_temporary_and_exit_non_zero() {
    let dir = tempfile::tempdir().unwrap();
    let p = slow_pipeline(dir.path());
    let p = p.to_str().unwrap();
    let reference = dir.path().join("reference");
    run(&["run", p, "--out", reference.to_str().unwrap()]);
    let clean = files(&reference);
    for (k, sig) in [(0, libc::SIGTERM), (1, libc::SIGINT)] {
        let out = dir.path().join(format!("out{k}"));
        let o = out.to_str().unwrap();
        let log = dir.path().join(format!("log{k}"));
        let mut child = spawn_run(p, o, &log);
        // Wait until a part is being written, then signal.
        let started = Instant::now();
        while temporaries(&out).iter().all(|t| !t.contains("part-")) {
            assert!(child.try_wait().unwrap().is_none(), "the run ended before a temporary was seen");
            assert!(started.elapsed() < Duration::from_secs(120));
            std::thread::sleep(Duration::from_millis(2));
        }
        signal(&child, sig);
        let status = child.wait().unwrap();
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(status.code(), Some(128 + sig), "{text}");
        assert!(text.contains("stopped by SIG") && text.contains("rerun the same command to resume"), "{text}");
        assert_eq!(temporaries(&out), Vec::<String>::new(), "{text}");
        run(&["run", p, "--out", o]);
        assert_same(&clean, &files(&out));
    }
}

#[test]
fn kills_at_random_moments_resume_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let p = slow_pipeline(dir.path());
    let p = p.to_str().unwrap();
    let reference = dir.path().join("reference");
    let t = Instant::now();
    run(&["run", p, "--out", reference.to_str().unwrap()]);
    let full = t.elapsed();
    let clean = files(&reference);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let log = dir.path().join("log");
    // Several SIGKILLs into one root, each after a random share of a full run's time, then
    // a run to the end: the result is the clean root, and no temporary outlives it.
    for _ in 0..4 {
        let mut child = spawn_run(p, o, &log);
        std::thread::sleep(full.mul_f64(rng.random_range(0.05..0.6)));
        let _ = child.kill();
        child.wait().unwrap();
    }
    run(&["run", p, "--out", o]);
    assert_eq!(temporaries(&out), Vec::<String>::new());
    assert_same(&clean, &files(&out));
}

#[test]
fn configuration_errors_stop_the_run_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such/model.safetensors");
    let cfg = common::TINY.replace("weights = \"random:0\"", &format!("weights = \"{}\"", missing.display()));
    let p = common::write_pipeline(dir.path(), "weights.toml", &cfg);
    let out = dir.path().join("out");
    let err = fails(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("encoder.weights") && err.contains("no-such/model.safetensors"), "{err}");
    assert!(!out.exists(), "nothing written");
    // A file that is not a model.
    std::fs::create_dir_all(missing.parent().unwrap()).unwrap();
    std::fs::write(&missing, b"not safetensors").unwrap();
    let err = fails(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("not a readable safetensors file"), "{err}");
    assert!(!out.exists(), "nothing written");

    // --device gpu (render.device and encoder.device) with no adapter fails before anything
    // runs: at encode's check, the first stage that needs the GPU, not when encode starts.
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let no_driver = [("VK_ICD_FILENAMES", "/nonexistent"), ("VK_DRIVER_FILES", "/nonexistent")];
    let r = common::unitedvln_env(
        &["run", p.to_str().unwrap(), "--out", out.to_str().unwrap(), "--device", "gpu"],
        &no_driver,
    );
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("no GPU adapter") && err.contains("stage encode: encoder.device = gpu"), "{err}");
    assert!(!out.exists(), "nothing written");
    // render.device alone is checked the same way.
    assert!(!common::TINY.contains("[render]"), "data_samples/tiny.toml has a [render] table now");
    let toml = format!("{}\n[render]\ndevice = \"gpu\"\n", common::TINY);
    let p = common::write_pipeline(dir.path(), "tiny-gpu.toml", &toml);
    let r = common::unitedvln_env(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()], &no_driver);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("no GPU adapter") && err.contains("stage render"), "{err}");
    assert!(!out.exists(), "nothing written");

    // A stage whose input is not there, in a pipeline that does not produce it.
    let cfg = common::TINY.replace("stages = [\"episodes\", \"simulate\", ", "stages = [");
    let p = common::write_pipeline(dir.path(), "noinput.toml", &cfg);
    let err = fails(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(err.contains("trajectories") && err.contains("run its stage first"), "{err}");
    assert!(!out.exists(), "nothing written");
}

#[test]
fn verify_checks_a_dataset_directory_and_names_each_missing_part() {
    let dir = tempfile::tempdir().unwrap();
    let p = pipeline(dir.path(), 2);
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    run(&["run", p.to_str().unwrap(), "--out", o]);
    let text = run_stdout(&["verify", &format!("{o}/renders")]);
    assert!(text.contains("renders: ok (2 parts"), "{text}");
    std::fs::remove_file(out.join("renders/part-00001-of-00002.parquet")).unwrap();
    let text = fails(&["verify", o]);
    assert!(
        text.contains("renders: 1 problem")
            && text.contains("part-00001-of-00002.parquet: listed in the manifest but the file is missing"),
        "{text}"
    );
    assert!(text.contains("1 of 9 datasets damaged or incomplete"), "{text}");
}

fn run_stdout(args: &[&str]) -> String {
    let out = common::unitedvln(args);
    common::ok(&out);
    String::from_utf8_lossy(&out.stdout).to_string()
}
