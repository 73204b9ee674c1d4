//! Releases: `release` makes an immutable, verifiable copy of a finished root; `verify` on it
//! checks every checksum, schema version and count of the card and names each mismatch;
//! `--rebuild` reruns the recorded pipeline to the same bytes; incomplete roots, damaged
//! parts, another pipeline file and an existing directory are refused.

mod common;

use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use unitedvln::release::manifest::ReleaseManifest;

fn run(args: &[&str]) -> String {
    let out = common::unitedvln(args);
    let stderr = common::ok(&out);
    String::from_utf8_lossy(&out.stdout).to_string() + &stderr
}

fn fails(args: &[&str]) -> String {
    let out = common::unitedvln(args);
    assert!(!out.status.success(), "expected a failure: {}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr)
}

/// What people read carries no Rust debug formatting.
fn no_debug_formatting(text: &str) {
    for bad in ["Some(", "None", "[\"", "Ok(", "Err(", "PathBuf"] {
        assert!(!text.contains(bad), "debug formatting '{bad}' in: {text}");
    }
}

/// The tiny pipeline, 3 steps per episode, with `episodes` episodes over `shards` shards,
/// run into `dir/root`.
fn finished_root(dir: &Path, episodes: u32, shards: u32) -> (PathBuf, PathBuf) {
    let cfg = common::TINY
        .replace("episodes_per_scene = 1", &format!("episodes_per_scene = {episodes}"))
        .replace("shards = 1", &format!("shards = {shards}"))
        .replace("max_steps = 6", "max_steps = 3");
    let p = common::write_pipeline(dir, "tiny.toml", &cfg);
    let root = dir.join("root");
    run(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    (p, root)
}

fn release(pipeline: &Path, root: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "release",
        root.to_str().unwrap(),
        "--pipeline",
        pipeline.to_str().unwrap(),
        "--name",
        "tiny-vln",
        "--version",
        "1.0.0",
        "--out",
        out.to_str().unwrap(),
        "--licence",
        "CC0-1.0 (simulator houses, no third-party inputs)",
        "--attribution",
        "UnitedVLN (Dai et al.)",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// A writable copy of a release, to damage.
fn copy_release(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let dst = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_release(&p, &dst);
        } else {
            std::fs::copy(&p, &dst).unwrap();
            let mut perm = std::fs::metadata(&dst).unwrap().permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&dst, perm).unwrap();
        }
    }
}

/// Rows of a dataset directory, summed over its parts' footers (independent of any manifest).
fn rows(dir: &Path) -> u64 {
    unitedvln::inspect::parts(dir)
        .unwrap()
        .iter()
        .map(|p| {
            let f = std::fs::File::open(p).unwrap();
            let b = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
            b.metadata().file_metadata().num_rows() as u64
        })
        .sum()
}

#[test]
fn a_release_verifies_and_rebuilds_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (p, root) = finished_root(dir.path(), 2, 2);
    let rel = dir.path().join("releases/tiny-vln-1.0.0");
    let text = release(&p, &root, &rel, &["--tar"]);
    assert!(text.contains("released tiny-vln 1.0.0"), "{text}");
    no_debug_formatting(&text);

    // The release holds every dataset of the root, byte for byte, with its manifest.
    let m = ReleaseManifest::read(&rel).unwrap();
    let datasets: Vec<String> = unitedvln::inspect::dataset_dirs(&root)
        .unwrap()
        .iter()
        .map(|d| d.file_name().unwrap().to_string_lossy().to_string())
        .collect();
    assert_eq!(m.datasets.keys().cloned().collect::<Vec<_>>(), datasets);
    for (name, d) in &m.datasets {
        for part in unitedvln::inspect::parts(&root.join(name)).unwrap() {
            let file = part.file_name().unwrap().to_string_lossy().to_string();
            assert_eq!(
                std::fs::read(&part).unwrap(),
                std::fs::read(rel.join(name).join(&file)).unwrap(),
                "{name}/{file}"
            );
            assert!(d.parts.contains_key(&file));
        }
        assert_eq!(d.rows, rows(&root.join(name)), "{name}");
        assert_eq!(d.shards, 2);
        assert!(d.archive.is_some());
    }
    assert_eq!(m.tool.version, env!("CARGO_PKG_VERSION"));
    assert!(!m.tool.source_commit.is_empty());
    assert_eq!(std::fs::read(rel.join("pipeline.toml")).unwrap(), std::fs::read(&p).unwrap());
    assert_eq!(m.seeds["simulator.seed"], 1);
    assert_eq!(m.seeds["encoder.weights"], "random:0");
    assert_eq!(m.licence, "CC0-1.0 (simulator houses, no third-party inputs)");
    // The CLIP datasets are the machine-dependent ones (gemm's kernels depend on the CPU).
    let dependent: Vec<&String> =
        m.datasets.iter().filter(|(_, d)| d.machine_dependent.is_some()).map(|(n, _)| n).collect();
    assert_eq!(dependent, ["clip_targets", "feature_cloud"]);

    // The card states the counts of the parts, the quality summary and how to load them.
    let card = std::fs::read_to_string(rel.join("README.md")).unwrap();
    let traj_rows = rows(&root.join("trajectories"));
    assert!(
        card.contains(&format!("| `trajectories` | {} | 2 |", unitedvln::release::card::thousands(traj_rows))),
        "{card}"
    );
    for needle in [
        "## Render quality",
        "PSNR mean",
        "import polars",
        "pyarrow.dataset",
        "import duckdb",
        "sha256sum -c SHA256SUMS",
    ] {
        assert!(card.contains(needle), "card lacks {needle}: {card}");
    }
    no_debug_formatting(&card);

    let report = run(&["verify", rel.to_str().unwrap()]);
    assert!(report.contains("every checksum, schema version and count of the card matches"), "{report}");
    assert_eq!(report.matches(": ok (").count(), datasets.len(), "{report}");
    no_debug_formatting(&report);

    // The archives hold the same files; GNU tar reads them where it is installed.
    if std::process::Command::new("tar").arg("--version").output().is_ok_and(|o| o.status.success()) {
        let x = dir.path().join("extracted");
        std::fs::create_dir(&x).unwrap();
        let st = std::process::Command::new("tar")
            .args(["--zstd", "-xf", rel.join("quality.tar.zst").to_str().unwrap(), "-C", x.to_str().unwrap()])
            .status()
            .unwrap();
        if st.success() {
            for f in ["_manifest.json", "part-00000-of-00002.parquet", "part-00001-of-00002.parquet"] {
                assert_eq!(
                    std::fs::read(x.join("quality").join(f)).unwrap(),
                    std::fs::read(rel.join("quality").join(f)).unwrap()
                );
            }
        }
    }

    // A rebuild reruns pipeline.toml into a scratch root and gets every byte again.
    let scratch = dir.path().join("scratch");
    let out = run(&["verify", rel.to_str().unwrap(), "--rebuild", "--scratch", scratch.to_str().unwrap()]);
    assert_eq!(out.matches(": identical (2 parts").count(), datasets.len(), "{out}");
    assert!(out.contains("every machine-independent dataset is byte-identical"), "{out}");
    assert!(!scratch.exists(), "the scratch root is removed unless --keep-scratch");

    // A release of some datasets holds only those.
    let some = dir.path().join("releases/some");
    release(&p, &root, &some, &["--datasets", "trajectories,episodes"]);
    let m = ReleaseManifest::read(&some).unwrap();
    assert_eq!(m.datasets.keys().cloned().collect::<Vec<_>>(), ["episodes", "trajectories"]);
    assert!(!some.join("quality").exists() && !some.join("episodes.tar.zst").exists());
    run(&["verify", some.to_str().unwrap()]);
}

/// Overwrites one byte in the middle of a file, keeping its size.
fn flip_byte(path: &Path) {
    let len = std::fs::metadata(path).unwrap().len();
    let mut f = std::fs::OpenOptions::new().read(true).write(true).open(path).unwrap();
    let mut b = [0u8; 1];
    f.seek(SeekFrom::Start(len / 2)).unwrap();
    std::io::Read::read_exact(&mut f, &mut b).unwrap();
    f.seek(SeekFrom::Start(len / 2)).unwrap();
    f.write_all(&[b[0] ^ 0x01]).unwrap();
}

#[test]
fn verify_names_every_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let (p, root) = finished_root(dir.path(), 1, 1);
    let rel = dir.path().join("rel");
    release(&p, &root, &rel, &[]);
    let case = |name: &str| {
        let c = dir.path().join(name);
        copy_release(&rel, &c);
        c
    };

    // A flipped byte in a part: its sha256, named, and SHA256SUMS agrees.
    let c = case("flipped");
    let part = c.join("point_cloud/part-00000-of-00001.parquet");
    flip_byte(&part);
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(r.contains("point_cloud: ") && r.contains(&format!("{}: sha256", part.display())), "{r}");
    assert!(r.contains("differs from the release manifest's") && r.contains("differs from SHA256SUMS's"), "{r}");
    assert!(r.contains("trajectories: ok"), "only the damaged dataset is blamed: {r}");
    no_debug_formatting(&r);

    // A missing part.
    let c = case("missing");
    let part = c.join("renders/part-00000-of-00001.parquet");
    std::fs::remove_file(&part).unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(r.contains(&format!("{}: missing", part.display())), "{r}");
    assert!(r.contains("SHA256SUMS: lists renders/part-00000-of-00001.parquet, which is not there"), "{r}");
    no_debug_formatting(&r);

    // A changed schema version, in the release manifest: every part of that dataset says
    // another version, and the manifest's checksum no longer matches SHA256SUMS.
    let c = case("schema-release");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(c.join("release.json")).unwrap()).unwrap();
    let v = m["datasets"]["trajectories"]["schema_version"].as_u64().unwrap();
    m["datasets"]["trajectories"]["schema_version"] = (v + 6).into();
    std::fs::write(c.join("release.json"), serde_json::to_string_pretty(&m).unwrap()).unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    let part = c.join("trajectories/part-00000-of-00001.parquet");
    assert!(
        r.contains(&format!(
            "{}: schema version {v} in its Parquet metadata, the release manifest records {}",
            part.display(),
            v + 6
        )),
        "{r}"
    );
    assert!(
        r.contains(&format!("trajectories/_manifest.json: schema version {v}, the release manifest records {}", v + 6)),
        "{r}"
    );
    assert!(r.contains("release.json: sha256"), "{r}");
    no_debug_formatting(&r);

    // ... and in a dataset's own manifest.
    let c = case("schema-dataset");
    let mp = c.join("quality/_manifest.json");
    let text = std::fs::read_to_string(&mp).unwrap();
    let v = m["datasets"]["quality"]["schema_version"].as_u64().unwrap();
    let edited = text.replacen(&format!("\"schema_version\": {v}"), &format!("\"schema_version\": {}", v + 1), 1);
    assert_ne!(edited, text);
    std::fs::write(&mp, edited).unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(
        r.contains(&format!("{}: schema version {}, the release manifest records {v}", mp.display(), v + 1)),
        "{r}"
    );
    assert!(r.contains(&format!("{}: ", mp.display())) && r.contains("quality: "), "{r}");

    // An edited card: a count that is not the parts' count, named, besides its checksum.
    let c = case("card");
    let card = std::fs::read_to_string(c.join("README.md")).unwrap();
    let n = rows(&root.join("episodes"));
    let edited = card.replace(&format!("| `episodes` | {n} |"), &format!("| `episodes` | {} |", n + 100));
    assert_ne!(edited, card);
    std::fs::write(c.join("README.md"), edited).unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(r.contains(&format!("README.md: says episodes has {} rows; its parts hold {n}", n + 100)), "{r}");
    assert!(r.contains("README.md: sha256"), "{r}");
    no_debug_formatting(&r);

    // Any other edit of the card is caught by its checksum.
    let c = case("card-text");
    let card = std::fs::read_to_string(c.join("README.md")).unwrap();
    std::fs::write(c.join("README.md"), card.replace("CC0-1.0", "MIT")).unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(r.contains("README.md: ") && r.contains("the release manifest records"), "{r}");

    // A file that is not part of the release.
    let c = case("extra");
    std::fs::write(c.join("episodes/part-00001-of-00001.parquet"), b"not a part").unwrap();
    let r = fails(&["verify", c.to_str().unwrap()]);
    assert!(r.contains("part-00001-of-00001.parquet: not part of the release"), "{r}");

    // The release itself was never touched.
    run(&["verify", rel.to_str().unwrap()]);
}

#[test]
fn release_refuses_what_it_cannot_vouch_for() {
    let dir = tempfile::tempdir().unwrap();
    let (p, root) = finished_root(dir.path(), 1, 1);
    let rel = dir.path().join("rel");
    let args = |out: &Path, pipeline: &Path| -> Vec<String> {
        [
            "release",
            root.to_str().unwrap(),
            "--pipeline",
            pipeline.to_str().unwrap(),
            "--name",
            "t",
            "--version",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--licence",
            "CC0-1.0",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let refuse = |a: Vec<String>| {
        let v: Vec<&str> = a.iter().map(String::as_str).collect();
        let r = fails(&v);
        no_debug_formatting(&r);
        r
    };
    // Nothing is left beside the release directory by a refusal.
    let leftovers = || -> Vec<String> {
        std::fs::read_dir(dir.path())
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|n| n.starts_with(".rel"))
            .collect()
    };

    // Another pipeline file than the one that made the root.
    let other = common::write_pipeline(
        dir.path(),
        "other.toml",
        &std::fs::read_to_string(&p).unwrap().replace("max_steps = 3", "max_steps = 4"),
    );
    let r = refuse(args(&rel, &other));
    assert!(r.contains("was made with another configuration than") && r.contains("other.toml"), "{r}");
    assert!(!rel.exists() && leftovers().is_empty(), "{:?}", leftovers());

    // A part whose bytes changed after it was written (same size).
    let part = root.join("gaussians/part-00000-of-00001.parquet");
    let clean = std::fs::read(&part).unwrap();
    flip_byte(&part);
    let r = refuse(args(&rel, &p));
    assert!(r.contains(&format!("{}: ", part.display())) && r.contains("sha256"), "{r}");
    assert!(!rel.exists() && leftovers().is_empty(), "{:?}", leftovers());
    std::fs::write(&part, &clean).unwrap();

    // An incomplete root: a missing part is named, with the command that lists them.
    let missing = root.join("renders/part-00000-of-00001.parquet");
    let saved = dir.path().join("saved.parquet");
    std::fs::rename(&missing, &saved).unwrap();
    let r = refuse(args(&rel, &p));
    assert!(
        r.contains("INCOMPLETE") && r.contains("part-00000-of-00001.parquet") && r.contains("unitedvln inspect"),
        "{r}"
    );
    assert!(!rel.exists() && leftovers().is_empty(), "{:?}", leftovers());
    std::fs::rename(&saved, &missing).unwrap();

    // A stale staging directory of a killed release is removed; the release goes through.
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let stale = dir.path().join(format!(".rel.{}.{dead}.tmp", unitedvln::dataset::temporary::host()));
    std::fs::create_dir(&stale).unwrap();
    std::fs::write(stale.join("half"), b"x").unwrap();
    let a = args(&rel, &p);
    run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!stale.exists() && leftovers().is_empty(), "{:?}", leftovers());
    run(&["verify", rel.to_str().unwrap()]);
    // The same with --out a bare name in the working directory.
    let stale = dir.path().join(format!(".rel2.{}.{dead}.tmp", unitedvln::dataset::temporary::host()));
    std::fs::create_dir(&stale).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_unitedvln"))
        .args(args(Path::new("rel2"), &p))
        .current_dir(dir.path())
        .output()
        .unwrap();
    common::ok(&out);
    assert!(!stale.exists() && dir.path().join("rel2/release.json").is_file());

    // SIGTERM at any moment leaves either no release or a whole one, and no staging directory.
    for delay_ms in [20, 120, 250, 400] {
        let out = dir.path().join(format!("rel-killed-{delay_ms}"));
        let a = args(&out, &p);
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_unitedvln"))
            .args(&a)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(delay_ms));
        // SAFETY: signals the child this test started.
        unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
        child.wait().unwrap();
        assert!(leftovers().is_empty(), "after SIGTERM at {delay_ms} ms: {:?}", leftovers());
        if out.exists() {
            run(&["verify", out.to_str().unwrap()]);
        }
    }

    // Releases are immutable: an existing directory is never written to.
    let before = common::snapshot(&rel);
    let r = refuse(args(&rel, &p));
    assert!(r.contains("exists") && r.contains("immutable"), "{r}");
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let r = refuse(args(&empty, &p));
    assert!(r.contains("exists"), "{r}");
    assert_eq!(common::snapshot(&rel).len(), before.len());
    for (a, b) in common::snapshot(&rel).iter().zip(&before) {
        assert!(a.0 == b.0 && a.1 == b.1 && a.2 == b.2, "{} changed", a.0);
    }
}
