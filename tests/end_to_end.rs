//! The tiny pipeline through `run`: reruns skip, changes redo only what they affect,
//! shards run alone, and bad input fails cleanly with nothing half-written.

mod common;

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, RecordBatch, UInt32Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

use unitedvln::pipeline::manifest::Manifest;

fn run(args: &[&str]) -> String {
    common::ok(&common::unitedvln(args))
}

#[test]
fn second_run_skips_everything_and_leaves_files_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let (p, out) = (p.to_str().unwrap().to_string(), dir.path().join("out"));
    let o = out.to_str().unwrap();
    let first = run(&["run", &p, "--out", o]);
    assert_eq!(first.matches(": wrote ").count(), 9, "{first}");
    let before = common::snapshot(&out);
    std::thread::sleep(std::time::Duration::from_millis(20));
    let second = run(&["run", &p, "--out", o]);
    assert_eq!(second.matches("up to date, skipped").count(), 9, "{second}");
    assert_eq!(second.matches(": wrote ").count(), 0, "{second}");
    let after = common::snapshot(&out);
    assert_eq!(before.len(), after.len());
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(a.0, b.0);
        assert!(a.1 == b.1, "{} changed", a.0);
        assert_eq!(a.2, b.2, "{} was rewritten", a.0);
    }
    // The manifest records what the part is.
    let m = Manifest::read(&out.join("point_cloud")).unwrap().unwrap();
    let e = m.part(0, 1).unwrap();
    assert_eq!(
        e.info.sha256,
        unitedvln::dataset::io::sha256_file(&out.join("point_cloud/part-00000-of-00001.parquet")).unwrap()
    );
    assert_eq!(m.stage, "project");
    assert!(e.stats.contains_key("invalid_depth"));
    let t = Manifest::read(&out.join("trajectories")).unwrap().unwrap();
    assert_eq!(e.input_fingerprint, t.part(0, 1).unwrap().info.sha256);

    // --force redoes every part, with the same bytes.
    let forced = run(&["run", &p, "--out", o, "--force"]);
    assert_eq!(forced.matches(": wrote ").count(), 9);
    for (a, b) in before.iter().zip(&common::snapshot(&out)) {
        assert!(a.1 == b.1, "{} differs after --force", a.0);
    }
}

#[test]
fn a_config_change_redoes_only_the_stages_it_affects() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let o = dir.path().join("out");
    run(&["run", p.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    let voxel = common::TINY.to_string() + "\n[project]\nvoxel_size = 0.05\n";
    let p2 = common::write_pipeline(dir.path(), "voxel.toml", &voxel);
    let log = run(&["run", p2.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    assert_eq!(log.matches("up to date, skipped").count(), 3, "episodes, simulate and encode: {log}");
    for stage in ["project", "stq", "gaussians", "render", "quality", "targets"] {
        assert!(log.contains(&format!("{stage} 0/1: wrote")), "{stage} is downstream of the change: {log}");
    }
    let m = Manifest::read(&o.join("point_cloud")).unwrap().unwrap();
    let e = m.part(0, 1).unwrap();
    assert!(e.info.rows < e.stats["points_before_voxel"], "voxels merge points");
}

#[test]
fn one_shard_runs_alone() {
    let dir = tempfile::tempdir().unwrap();
    let cfg =
        common::TINY.replace("episodes_per_scene = 1", "episodes_per_scene = 4").replace("scenes = 1", "scenes = 2");
    let p = common::write_pipeline(dir.path(), "four.toml", &cfg);
    let o = dir.path().join("out");
    for i in 0..3 {
        run(&["run", p.to_str().unwrap(), "--out", o.to_str().unwrap(), "--shard", &format!("{i}/3")]);
    }
    let m = Manifest::read(&o.join("episodes")).unwrap().unwrap();
    assert_eq!(m.parts.len(), 3);
    let total: u64 = m.parts.values().map(|e| e.info.rows).sum();
    assert_eq!(total, 8, "every episode lands in exactly one shard");
    let log = run(&["run", p.to_str().unwrap(), "--out", o.to_str().unwrap(), "--shard", "1/3"]);
    assert_eq!(log.matches("up to date, skipped").count(), 9, "{log}");
}

#[test]
fn a_bad_row_fails_naming_file_and_row_with_no_partial_output() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::TINY
        .replace(", \"project\", \"encode\", \"stq\", \"gaussians\", \"render\", \"quality\", \"targets\"]", "]");
    assert!(cfg.contains("stages = [\"episodes\", \"simulate\"]"));
    let p = common::write_pipeline(dir.path(), "sim.toml", &cfg);
    let o = dir.path().join("out");
    run(&["run", p.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    // Corrupt row 5 of the trajectories part: a width that does not match its image.
    let part = o.join("trajectories/part-00000-of-00001.parquet");
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&part).unwrap()).unwrap();
    let schema = reader.schema().clone();
    let batches: Vec<RecordBatch> = reader.build().unwrap().map(|b| b.unwrap()).collect();
    let mut w = ArrowWriter::try_new(std::fs::File::create(&part).unwrap(), schema.clone(), None).unwrap();
    let mut row = 0;
    for b in batches {
        let idx = schema.index_of("width").unwrap();
        let old = b.column(idx).as_any().downcast_ref::<UInt32Array>().unwrap();
        let new: UInt32Array =
            (0..old.len()).map(|i| if row + i == 5 { Some(31) } else { Some(old.value(i)) }).collect();
        let mut cols: Vec<ArrayRef> = b.columns().to_vec();
        cols[idx] = Arc::new(new);
        row += b.num_rows();
        w.write(&RecordBatch::try_new(schema.clone(), cols).unwrap()).unwrap();
    }
    w.close().unwrap();
    // The manifest describes the new file (as if a tool had written both), so the integrity
    // check passes and the row check is what stops the stage.
    let mpath = Manifest::path(&o.join("trajectories"));
    let mut m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    let e = &mut m["parts"]["part-00000-of-00001.parquet"];
    e["bytes"] = std::fs::metadata(&part).unwrap().len().into();
    e["sha256"] = unitedvln::dataset::io::sha256_file(&part).unwrap().into();
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();

    let full = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let out = common::unitedvln(&["project", full.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("part-00000-of-00001.parquet: row 5") && stderr.contains("rgb"), "{stderr}");
    let pc = o.join("point_cloud");
    let left: Vec<_> =
        if pc.exists() { std::fs::read_dir(&pc).unwrap().map(|e| e.unwrap().file_name()).collect() } else { vec![] };
    assert!(left.iter().all(|n| n.to_string_lossy().ends_with(".lock")), "nothing half-written: {left:?}");
}

#[test]
fn a_stage_without_its_input_says_what_to_run() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let o = dir.path().join("out");
    let out = common::unitedvln(&["project", p.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("trajectories") && stderr.contains("run its stage first"), "{stderr}");
}

#[test]
fn inspect_reports_rows_and_schema() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let o = dir.path().join("out");
    run(&["run", p.to_str().unwrap(), "--out", o.to_str().unwrap()]);
    let out = common::unitedvln(&["inspect", o.join("trajectories").to_str().unwrap()]);
    common::ok(&out);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("part-00000-of-00001.parquet") && text.contains("schema v1 ok"), "{text}");
    assert!(text.contains("total: 1 part, ") && !text.contains("1 parts"), "{text}");
    let m = Manifest::read(&o.join("trajectories")).unwrap().unwrap();
    assert!(text.contains(&format!(" {} ", m.part(0, 1).unwrap().info.rows)), "{text}");
    assert!(text.contains("candidates"));
}
