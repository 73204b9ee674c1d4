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
    let all =
        r#""episodes", "simulate", "project", "encode", "stq", "gaussians", "render", "quality", "targets", "fuse""#;
    // fuse with the tiny fuse pipeline's networks, I_g splatted at 32².
    let tiny_fuse = include_str!("../data_samples/tiny_fuse.toml");
    let fuse = tiny_fuse[tiny_fuse.find("[fuse]").unwrap()..].replace("[fuse]\n", "[fuse]\nimage_size = 32\n");
    let toml = format!("{}\n{fuse}", mesh_toml(all, &scenes, &file, ""));
    let p = common::write_pipeline(dir.path(), "mesh.toml", &toml);
    let root = dir.path().join("mesh");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));

    // Every field of the episode file lands in `episodes`.
    let ep_path = part_path(&root, "episodes", 0, 1);
    let batch = read_part(&ep_path, spec("episodes").unwrap()).unwrap().remove(0);
    let text = |name: &str| {
        batch.column_by_name(name).unwrap().as_any().downcast_ref::<StringArray>().unwrap().value(0).to_string()
    };
    assert_eq!(text("episode_id"), "val_unseen-simhouse-1-000-17");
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
    // Future nodes on the mesh world: a row per candidate, geodesics on its cast nav grid.
    let steps = unitedvln::dataset::trajectories::read_step_context(&part_path(&root, "trajectories", 0, 1)).unwrap();
    let nodes = read_part(&part_path(&root, "future_nodes", 0, 1), spec("future_nodes").unwrap()).unwrap();
    let candidates: usize = steps.iter().map(|s| s.candidates.len()).sum();
    assert_eq!(nodes.iter().map(|b| b.num_rows()).sum::<usize>(), candidates);
    // Per step: how many candidates reach the goal, how many are the teacher.
    let mut per_step: std::collections::BTreeMap<u32, (usize, usize)> = Default::default();
    for b in &nodes {
        let step = b.column_by_name("step").unwrap().as_any().downcast_ref::<arrow::array::UInt32Array>().unwrap();
        let goal = b.column_by_name("goal_distance").unwrap();
        let t = b.column_by_name("teacher").unwrap().as_any().downcast_ref::<arrow::array::BooleanArray>().unwrap();
        for r in 0..b.num_rows() {
            let e = per_step.entry(step.value(r)).or_default();
            e.0 += goal.is_valid(r) as usize;
            e.1 += t.value(r) as usize;
        }
    }
    let reachable: usize = per_step.values().map(|e| e.0).sum();
    assert!(
        reachable * 2 >= candidates,
        "{reachable} of {candidates} candidates reach the goal on the mesh's nav grid"
    );
    for (step, (reach, teachers)) in per_step {
        assert_eq!(teachers, (reach > 0) as usize, "step {step}: one teacher where a candidate reaches the goal");
    }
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

fn write_png(path: &Path, w: u32, h: u32, colour: png::ColorType, depth: png::BitDepth, data: &[u8]) {
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(colour);
    enc.set_depth(depth);
    enc.write_header().unwrap().write_image_data(data).unwrap();
}

const FRAME_INTRINSICS: unitedvln::geometry::Intrinsics =
    unitedvln::geometry::Intrinsics { fx: 14.0, fy: 14.0, cx: 12.0, cy: 10.0, width: 24, height: 20 };

/// Frames of the tiny house at random standing poses (random heading, a little pitch),
/// rendered by the simulator at 24×20 with its depth in millimetres.
fn simulator_frames(
    n: usize,
) -> Vec<(unitedvln::geometry::Pose, unitedvln::geometry::Intrinsics, unitedvln::sim::View)> {
    use nalgebra::{Rotation3, Vector3};
    use rand::{Rng, SeedableRng};
    let cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    let house = scene_house(&cfg, 0);
    let cells = house.nav.navigable_cells();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let intr = FRAME_INTRINSICS;
    (0..n)
        .map(|_| {
            let (i, j) = cells[rng.random_range(0..cells.len())];
            let (x, z) = house.nav.centre(i, j);
            let base = unitedvln::geometry::Pose::from_heading(
                Vector3::new(x, 1.3, z),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
            let pitch = Rotation3::from_axis_angle(&Vector3::x_axis(), rng.random_range(-0.2..0.2));
            let pose = unitedvln::geometry::Pose::new(base.rotation * pitch, base.translation);
            let mut view = unitedvln::sim::render_view(&house.scene, &pose, &intr, cfg.camera.max_depth);
            // What a 16-bit millimetre depth PNG can hold.
            for d in &mut view.depth {
                *d = ((*d as f64 * 1000.0).round() / 1000.0) as f32;
            }
            (pose, intr, view)
        })
        .collect()
}

/// A frame's colour as an 8-bit RGB PNG and its depth as a 16-bit millimetre PNG.
fn write_frame_pngs(rgb: &Path, depth: &Path, view: &unitedvln::sim::View) {
    let (w, h) = (FRAME_INTRINSICS.width, FRAME_INTRINSICS.height);
    let mm: Vec<u8> = view.depth.iter().flat_map(|&d| ((d as f64 * 1000.0).round() as u16).to_be_bytes()).collect();
    write_png(rgb, w, h, png::ColorType::Rgb, png::BitDepth::Eight, &view.rgb);
    write_png(depth, w, h, png::ColorType::Grayscale, png::BitDepth::Sixteen, &mm);
}

fn row_major(pose: &unitedvln::geometry::Pose) -> Vec<f64> {
    let m = pose.matrix();
    (0..4).flat_map(|r| (0..4).map(move |c| m[(r, c)])).collect()
}

fn write_seven_scenes(
    dir: &Path,
    frames: &[(unitedvln::geometry::Pose, unitedvln::geometry::Intrinsics, unitedvln::sim::View)],
) {
    std::fs::create_dir_all(dir).unwrap();
    let i = frames[0].1;
    std::fs::write(dir.join("camera-intrinsics.txt"), format!("{} 0 {}\n0 {} {}\n0 0 1\n", i.fx, i.cx, i.fy, i.cy))
        .unwrap();
    for (k, (pose, _, view)) in frames.iter().enumerate() {
        write_frame_pngs(
            &dir.join(format!("frame-{k:06}.color.png")),
            &dir.join(format!("frame-{k:06}.depth.png")),
            view,
        );
        let m = row_major(pose);
        let text: String = m.chunks(4).map(|r| format!("{} {} {} {}\n", r[0], r[1], r[2], r[3])).collect();
        std::fs::write(dir.join(format!("frame-{k:06}.pose.txt")), text).unwrap();
    }
}

fn write_transforms(
    dir: &Path,
    frames: &[(unitedvln::geometry::Pose, unitedvln::geometry::Intrinsics, unitedvln::sim::View)],
) {
    std::fs::create_dir_all(dir.join("images")).unwrap();
    let i = frames[0].1;
    let mut list = Vec::new();
    for (k, (pose, _, view)) in frames.iter().enumerate() {
        write_frame_pngs(
            &dir.join(format!("images/frame_{k:05}.png")),
            &dir.join(format!("images/depth_{k:05}.png")),
            view,
        );
        // OpenCV camera axes to nerfstudio's OpenGL ones: flip camera y and z.
        let mut m = row_major(pose);
        for r in 0..3 {
            m[r * 4 + 1] = -m[r * 4 + 1];
            m[r * 4 + 2] = -m[r * 4 + 2];
        }
        list.push(serde_json::json!({
            "file_path": format!("images/frame_{k:05}.png"),
            "depth_file_path": format!("images/depth_{k:05}.png"),
            "transform_matrix": m.chunks(4).map(|r| r.to_vec()).collect::<Vec<_>>(),
        }));
    }
    let doc = serde_json::json!({"fl_x": i.fx, "fl_y": i.fy, "cx": i.cx, "cy": i.cy, "w": i.width, "h": i.height, "frames": list});
    std::fs::write(dir.join("transforms.json"), serde_json::to_string_pretty(&doc).unwrap()).unwrap();
}

fn capture_toml(path: &Path) -> String {
    capture_toml_holding_out(path, 3)
}

fn capture_toml_holding_out(path: &Path, every: usize) -> String {
    let stages = r#""episodes", "simulate", "project", "stq", "gaussians", "render", "quality""#;
    format!(
        "{}\n[world]\nkind = \"capture\"\n\n[capture]\npath = \"{}\"\nholdout_every = {every}\n",
        simulator_toml(stages),
        path.display()
    )
}

/// The point cloud of a run, by step: (xyz, rgb) in stored order.
fn point_cloud(root: &Path) -> Vec<(u32, [f32; 3], [u8; 3])> {
    use arrow::array::{Float32Array, UInt32Array, UInt8Array};
    let path = part_path(root, "point_cloud", 0, 1);
    let mut out = Vec::new();
    for b in read_part(&path, spec("point_cloud").unwrap()).unwrap() {
        let f = |n: &str| b.column_by_name(n).unwrap().as_any().downcast_ref::<Float32Array>().unwrap().clone();
        let u = |n: &str| b.column_by_name(n).unwrap().as_any().downcast_ref::<UInt8Array>().unwrap().clone();
        let steps = b.column_by_name("step").unwrap().as_any().downcast_ref::<UInt32Array>().unwrap().clone();
        let (x, y, z, r, g, bl) = (f("x"), f("y"), f("z"), u("r"), u("g"), u("b"));
        for k in 0..b.num_rows() {
            out.push((steps.value(k), [x.value(k), y.value(k), z.value(k)], [r.value(k), g.value(k), bl.value(k)]));
        }
    }
    out
}

#[test]
fn a_capture_as_seven_scenes_and_as_transforms_json_gives_the_frames_point_cloud_and_holdout_quality() {
    let dir = tempfile::tempdir().unwrap();
    let frames = simulator_frames(7);
    write_seven_scenes(&dir.path().join("seven"), &frames);
    write_transforms(&dir.path().join("nerfstudio"), &frames);
    let max_depth = PipelineConfig::parse(common::TINY, "tiny").unwrap().camera.max_depth;

    // Projecting the frames that are steps (holdout_every = 3 holds out frames 2 and 5).
    let steps: Vec<usize> = (0..frames.len()).filter(|k| k % 3 != 2).collect();
    let mut expected = Vec::new();
    for (step, &k) in steps.iter().enumerate() {
        let (pose, intr, view) = &frames[k];
        let row = unitedvln::dataset::trajectories::ViewRow {
            episode_id: String::new(),
            step: step as u32,
            view: 0,
            pose: *pose,
            intrinsics: *intr,
            rgb: view.rgb.clone(),
            depth: view.depth.clone(),
        };
        let (pts, _) = unitedvln::stages::project::project_view(&row, max_depth);
        expected.extend(pts.xyz.iter().zip(&pts.rgb).map(|(p, c)| (step as u32, *p, *c)));
    }
    assert!(expected.len() > 1000);

    for layout in ["seven", "nerfstudio"] {
        let root = dir.path().join(format!("out-{layout}"));
        let p = common::write_pipeline(dir.path(), &format!("{layout}.toml"), &capture_toml(&dir.path().join(layout)));
        common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));
        let got = point_cloud(&root);
        assert_eq!(got.len(), expected.len(), "{layout}: points");
        for (a, b) in got.iter().zip(&expected) {
            assert_eq!((a.0, a.2), (b.0, b.2), "{layout}: step and colour");
            for i in 0..3 {
                assert!((a.1[i] - b.1[i]).abs() < 2e-5, "{layout}: {:?} vs {:?}", a.1, b.1);
            }
        }
        // Quality rows for the held-out frames, against their own photos.
        let q = read_part(&part_path(&root, "quality", 0, 1), spec("quality").unwrap()).unwrap();
        let kinds: Vec<String> = q
            .iter()
            .flat_map(|b| {
                let k = b.column_by_name("kind").unwrap().as_any().downcast_ref::<StringArray>().unwrap().clone();
                (0..b.num_rows()).map(move |r| k.value(r).to_string()).collect::<Vec<_>>()
            })
            .collect();
        assert_eq!(kinds, vec!["holdout", "holdout"], "{layout}: one quality row per held-out frame");
        let r = read_part(&part_path(&root, "renders", 0, 1), spec("renders").unwrap()).unwrap();
        let gt =
            r[0].column_by_name("gt_rgb").unwrap().as_any().downcast_ref::<arrow::array::ListArray>().unwrap().value(0);
        let gt = gt.as_any().downcast_ref::<arrow::array::UInt8Array>().unwrap().values().to_vec();
        assert_eq!(gt, frames[2].2.rgb, "{layout}: ground truth is the held-out photo");
    }
}

#[test]
fn more_held_out_frames_than_one_render_batch_all_get_a_row_in_frame_order() {
    use arrow::array::UInt32Array;
    let dir = tempfile::tempdir().unwrap();
    let frames = simulator_frames(19);
    write_seven_scenes(&dir.path().join("seven"), &frames);
    let root = dir.path().join("out");
    let p = common::write_pipeline(dir.path(), "c.toml", &capture_toml_holding_out(&dir.path().join("seven"), 2));
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", root.to_str().unwrap()]));
    let r = read_part(&part_path(&root, "renders", 0, 1), spec("renders").unwrap()).unwrap();
    let column = |name: &str| -> Vec<u32> {
        r.iter()
            .flat_map(|b| {
                b.column_by_name(name).unwrap().as_any().downcast_ref::<UInt32Array>().unwrap().values().to_vec()
            })
            .collect()
    };
    // Frames 1, 3, …, 17 are held out: 9, more than one batch of 8.
    assert_eq!(column("candidate"), (0..9).map(|k| 2 * k + 1).collect::<Vec<u32>>());
    assert_eq!(column("target"), (0..9).collect::<Vec<u32>>());
    for (b, k) in
        r.iter().flat_map(|b| (0..b.num_rows()).map(move |i| (b, i))).zip([1usize, 3, 5, 7, 9, 11, 13, 15, 17])
    {
        let gt =
            b.0.column_by_name("gt_rgb")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow::array::ListArray>()
                .unwrap()
                .value(b.1);
        let gt = gt.as_any().downcast_ref::<arrow::array::UInt8Array>().unwrap().values().to_vec();
        assert_eq!(gt, frames[k].2.rgb, "held-out frame {k}'s photo");
    }
}
