//! Mesh worlds with VLN-CE episode files, end to end: a simulator house exported as GLB and
//! an R2R-CE-format `json.gz` of its episode, run through the pipeline as a user with MP3D
//! scenes would, give the trajectories the simulator gives (same poses, same depth), and
//! the rest of the chain runs on them as on the simulator.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};

use arrow::array::{Array, Int64Array, StringArray};
use unitedvln::dataset::episodes::read_episodes;
use unitedvln::dataset::trajectories::decode_views;
use unitedvln::dataset::{part_path, read_part, spec};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::world::mesh::export::{export_scene, ExportOptions};
use unitedvln::world::simulator::scene_house;

const SCENE_ID: &str = "sim/simhouse-1-000.glb";

fn simulator_toml(stages: &str) -> String {
    common::TINY.replace(
        r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets"]"#,
        &format!("stages = [{stages}]"),
    )
}

/// The tiny pipeline on a mesh world: scenes under `scenes`, episodes from `episodes`.
fn mesh_toml(stages: &str, scenes: &Path, episodes: &Path, extra_world: &str) -> String {
    format!(
        "{}\n[world]\nkind = \"mesh\"\nscenes_dir = \"{}\"\n{extra_world}\n\n[vlnce]\npath = \"{}\"\nsplits = [\"val_unseen\"]\n",
        simulator_toml(stages),
        scenes.display(),
        episodes.display()
    )
}

fn gz_json(path: &Path, value: &serde_json::Value) {
    let file = std::fs::File::create(path).unwrap();
    let mut gz = flate2::write::GzEncoder::new(file, flate2::Compression::default());
    gz.write_all(serde_json::to_string(value).unwrap().as_bytes()).unwrap();
    gz.finish().unwrap();
}

/// Runs the simulator's `episodes` and `simulate`, exports its house as GLB and writes its
/// episodes as an R2R-CE split file. Returns (simulator root, scenes dir, episode file).
fn prepare(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let sim_root = dir.join("sim");
    let p = common::write_pipeline(dir, "sim.toml", &simulator_toml(r#""episodes", "simulate""#));
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", sim_root.to_str().unwrap()]));

    let cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    let scenes = dir.join("scene_datasets");
    std::fs::create_dir_all(scenes.join("sim")).unwrap();
    export_scene(&scene_house(&cfg, 0).scene, &scenes.join(SCENE_ID), &ExportOptions::default()).unwrap();

    let eps = read_episodes(&part_path(&sim_root, "episodes", 0, 1)).unwrap();
    assert_eq!(eps.len(), 1);
    let e = &eps[0];
    let h = e.start_heading;
    let episode = serde_json::json!({
        "episode_id": 17,
        "trajectory_id": 4021,
        "scene_id": SCENE_ID,
        "start_position": e.reference_path[0],
        "start_rotation": [0.0, (h / 2.0).sin(), 0.0, (h / 2.0).cos()],
        "info": {"geodesic_distance": 7.25},
        "goals": [{"position": e.reference_path.last().unwrap(), "radius": 3.0}],
        "instruction": {"instruction_text": "Walk past the sofa and stop at the door.", "instruction_tokens": [5, 9, 2]},
        "reference_path": e.reference_path,
    });
    let file = dir.join("val_unseen.json.gz");
    gz_json(&file, &serde_json::json!({"episodes": [episode], "instruction_vocab": {"word_list": []}}));
    (sim_root, scenes, file)
}

#[test]
fn an_exported_house_with_an_r2r_ce_episode_gives_the_simulators_trajectories_and_the_whole_chain() {
    let dir = tempfile::tempdir().unwrap();
    let (sim_root, scenes, file) = prepare(dir.path());
    let all = r#""episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets""#;
    let p = common::write_pipeline(dir.path(), "mesh.toml", &mesh_toml(all, &scenes, &file, ""));
    let root = dir.path().join("mesh");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));

    // Every field of the episode file lands in `episodes`.
    let ep_path = part_path(&root, "episodes", 0, 1);
    let batch = read_part(&ep_path, spec("episodes").unwrap()).unwrap().remove(0);
    let text = |name: &str| {
        batch.column_by_name(name).unwrap().as_any().downcast_ref::<StringArray>().unwrap().value(0).to_string()
    };
    assert_eq!(text("episode_id"), "val_unseen-17");
    assert_eq!(text("scene_id"), SCENE_ID);
    assert_eq!(text("split"), "val_unseen");
    assert_eq!(text("instruction"), "Walk past the sofa and stop at the door.");
    assert_eq!(text("language"), "en-US");
    assert_eq!(text("source_file"), "val_unseen.json.gz");
    let traj = batch.column_by_name("trajectory_id").unwrap().as_any().downcast_ref::<Int64Array>().unwrap();
    assert_eq!(traj.value(0), 4021);
    assert!(batch.column_by_name("instruction_id").unwrap().is_null(0));
    let mesh_eps = read_episodes(&ep_path).unwrap();
    let sim_eps = read_episodes(&part_path(&sim_root, "episodes", 0, 1)).unwrap();
    assert_eq!(mesh_eps[0].reference_path, sim_eps[0].reference_path);
    assert!((mesh_eps[0].start_heading - sim_eps[0].start_heading).abs() < 1e-5, "heading from start_rotation");

    // Same poses, same depth as the box ray caster on all but edge pixels.
    let views = |root: &Path| {
        let path = part_path(root, "trajectories", 0, 1);
        let mut out = Vec::new();
        let mut first = 0;
        for b in read_part(&path, spec("trajectories").unwrap()).unwrap() {
            out.extend(decode_views(&b, &path, first).unwrap());
            first += b.num_rows();
        }
        out
    };
    let (sim, mesh) = (views(&sim_root), views(&root));
    assert_eq!(sim.len(), mesh.len());
    let (mut pixels, mut depth_off, mut colour_sum) = (0usize, 0usize, 0f64);
    for (a, b) in sim.iter().zip(&mesh) {
        assert_eq!((a.step, a.view), (b.step, b.view));
        assert_eq!(a.pose.to_row_major(), b.pose.to_row_major());
        for (da, db) in a.depth.iter().zip(&b.depth) {
            pixels += 1;
            if (da - db).abs() > 1e-4 * da.abs().max(1e-3) {
                depth_off += 1;
            }
        }
        colour_sum += a.rgb.iter().zip(&b.rgb).map(|(&x, &y)| (x as f64 - y as f64).abs()).sum::<f64>();
    }
    let colour_mae = colour_sum / (3 * pixels) as f64;
    eprintln!("mesh vs simulator: {depth_off} of {pixels} depth pixels differ by more than 1e-4 relative; colour MAE {colour_mae:.2}/255");
    assert!(depth_off * 100 < pixels * 3, "{depth_off} of {pixels} depth pixels differ");
    assert!(colour_mae < 2.0, "colour MAE {colour_mae}");

    // The chain after `simulate` runs as for the simulator: quality rows for the renders.
    let quality = part_path(&root, "quality", 0, 1);
    let rows: usize = read_part(&quality, spec("quality").unwrap()).unwrap().iter().map(|b| b.num_rows()).sum();
    assert!(rows > 0, "quality rows for the mesh world's renders");
    common::ok(&common::unitedvln(&["verify", root.to_str().unwrap()]));
}

#[test]
fn an_episode_whose_scene_file_is_missing_is_an_error_naming_both_or_skipped_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let (_, scenes, file) = prepare(dir.path());
    std::fs::remove_file(scenes.join(SCENE_ID)).unwrap();
    let root = dir.path().join("mesh");
    let p =
        common::write_pipeline(dir.path(), "mesh.toml", &mesh_toml(r#""episodes", "simulate""#, &scenes, &file, ""));
    let out = common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("val_unseen.json.gz") && err.contains("episode 17") && err.contains(SCENE_ID), "{err}");
    assert!(!part_path(&root, "episodes", 0, 1).exists(), "nothing written");

    let p = common::write_pipeline(
        dir.path(),
        "skip.toml",
        &mesh_toml(r#""episodes""#, &scenes, &file, "missing_scenes = \"skip\""),
    );
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));
    let m = unitedvln::pipeline::manifest::Manifest::read(&root.join("episodes")).unwrap().unwrap();
    let part = m.part(0, 1).unwrap();
    assert_eq!(part.stats.get("skipped_missing_scene"), Some(&1));
    assert_eq!(part.stats.get("episodes"), Some(&0));
}
