//! `render.feature_maps`: the `renders` dataset gains a feature map per view (the step's
//! feature Gaussians splatted at `render.feature_map_size`), absent at the default; a stored
//! map is the splat of `fuse::feature_gaussians` of the step, its layout is the rgb's
//! (row-major, channel-last), and settings it cannot run with fail before anything runs.

mod common;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, ListArray, RecordBatch, StringArray, UInt32Array,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use unitedvln::dataset::feature_cloud::FeatureCloud;
use unitedvln::dataset::intervals::for_each_step;
use unitedvln::dataset::trajectories::{read_step_context, StepContext};
use unitedvln::dataset::{self, PartWriter};
use unitedvln::pipeline::config::PipelineConfig;
use unitedvln::pipeline::{ShardContext, Stage};
use unitedvln::render::splat::{render_views, SplatCamera, SplatSettings};
use unitedvln::render::volume::CloudIndex;
use unitedvln::stages::render::{step_gaussians, targets, RenderStage};

/// Feature width of the tiny pipeline's cloud (encoder.model.hidden, patch_features = hidden).
const D: usize = 64;

const STAGES: &str = r#"stages = ["episodes", "simulate", "project", "encode", "stq", "gaussians", "render"]"#;

/// `data_samples/tiny_fuse.toml` (32×32 views, a tiny CLIP) run up to `render` on the CPU,
/// with `render` lines `extra` and the stage list `stages`.
fn toml_with(stages: &str, extra: &str) -> String {
    let base = include_str!("../data_samples/tiny_fuse.toml");
    let line = base.lines().find(|l| l.starts_with("stages = ")).unwrap();
    format!("{}\n[render]\ndevice = \"cpu\"\n{extra}\n", base.replace(line, stages))
}

fn run(dir: &Path, extra: &str) -> (PathBuf, PathBuf) {
    let p = common::write_pipeline(dir, "fm.toml", &toml_with(STAGES, extra));
    let out = dir.join("out");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    (p, out)
}

fn part(out: &Path, dataset: &str) -> PathBuf {
    out.join(dataset).join("part-00000-of-00001.parquet")
}

fn read_batches(path: &Path) -> Vec<RecordBatch> {
    let f = std::fs::File::open(path).unwrap();
    ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap().map(|b| b.unwrap()).collect()
}

/// One row of renders, the columns these tests look at.
struct View {
    episode: String,
    step: u32,
    target: u32,
    view: u32,
    width: u32,
    height: u32,
    c2w: Vec<f32>,
    rgb: Vec<f32>,
    /// (feature_map, feature_map_size, feature_width) where the columns exist.
    map: Option<(Vec<f32>, u32, u32)>,
}

fn read_views(path: &Path) -> Vec<View> {
    let mut out = Vec::new();
    for b in read_batches(path) {
        let col = |n: &str| b.column_by_name(n).cloned();
        let u = |n: &str| col(n).unwrap().as_any().downcast_ref::<UInt32Array>().unwrap().clone();
        let ids = col("episode_id").unwrap().as_any().downcast_ref::<StringArray>().unwrap().clone();
        let (steps, targets, views, ws, hs) = (u("step"), u("target"), u("view"), u("width"), u("height"));
        let c2w = col("c2w").unwrap().as_any().downcast_ref::<FixedSizeListArray>().unwrap().clone();
        let rgb = col("rgb").unwrap().as_any().downcast_ref::<ListArray>().unwrap().clone();
        let maps = col("feature_map").map(|c| c.as_any().downcast_ref::<FixedSizeListArray>().unwrap().clone());
        let floats = |a: ArrayRef| a.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
        for r in 0..b.num_rows() {
            out.push(View {
                episode: ids.value(r).to_string(),
                step: steps.value(r),
                target: targets.value(r),
                view: views.value(r),
                width: ws.value(r),
                height: hs.value(r),
                c2w: floats(c2w.value(r)),
                rgb: floats(rgb.value(r)),
                map: maps
                    .as_ref()
                    .map(|m| (floats(m.value(r)), u("feature_map_size").value(r), u("feature_width").value(r))),
            });
        }
    }
    out
}

fn manifest(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("renders/_manifest.json")).unwrap()).unwrap()
}

#[test]
fn feature_maps_are_stored_for_every_view_and_absent_by_default() {
    let off_dir = tempfile::tempdir().unwrap();
    let (_, off) = run(off_dir.path(), "");
    let on_dir = tempfile::tempdir().unwrap();
    let (_, on) = run(on_dir.path(), "feature_maps = true\nfeature_map_size = 8");

    // Off: no column, no input, no key in the configuration (the cache key of before).
    let schema = read_batches(&part(&off, "renders"))[0].schema();
    for c in ["feature_map", "feature_map_size", "feature_width"] {
        assert!(schema.field_with_name(c).is_err(), "{c} written with render.feature_maps off");
    }
    let m = manifest(&off);
    assert_eq!(m["inputs"], serde_json::json!(["gaussians", "trajectories"]));
    assert!(m["config"].get("feature_maps").is_none() && m["config"]["render"].get("feature_maps").is_none());
    assert!(m["config"]["render"].get("feature_map_size").is_none());

    // On: every view has a finite map of side 8 and the cloud's width; the rest is as off.
    let m = manifest(&on);
    assert_eq!(m["inputs"], serde_json::json!(["gaussians", "trajectories", "feature_cloud"]));
    assert_eq!(m["config"]["feature_maps"]["size"], 8);
    assert_eq!(m["config"]["feature_maps"]["width"], D);
    let (a, b) = (read_views(&part(&off, "renders")), read_views(&part(&on, "renders")));
    assert!(!b.is_empty() && a.len() == b.len());
    let mut nonzero = 0;
    for (x, y) in a.iter().zip(&b) {
        assert!(x.map.is_none());
        assert_eq!((&x.episode, x.step, x.target, x.view), (&y.episode, y.step, y.target, y.view));
        assert!(x.rgb == y.rgb && x.c2w == y.c2w, "the image changed with feature maps on");
        let (map, side, width) = y.map.as_ref().unwrap();
        assert_eq!((*side, *width as usize), (8, D));
        assert_eq!(map.len(), 8 * 8 * D);
        assert!(map.iter().all(|v| v.is_finite()));
        nonzero += map.iter().any(|&v| v != 0.0) as usize;
    }
    assert!(nonzero > b.len() / 2, "{nonzero} of {} maps hold anything", b.len());
    // The parts pass the schema check, the CLI's too, and quality read them.
    dataset::validate_part(&part(&on, "renders"), dataset::spec("renders").unwrap()).unwrap();
    common::ok(&common::unitedvln(&["schema", "validate", on.join("renders").to_str().unwrap()]));

    // A file with one of the feature-map columns but not the others is rejected by name.
    let batches = read_batches(&part(&on, "renders"));
    let schema = batches[0].schema();
    let keep: Vec<usize> = (0..schema.fields().len()).filter(|&i| schema.field(i).name() != "feature_width").collect();
    let cut: Vec<RecordBatch> = batches.iter().map(|b| b.project(&keep).unwrap()).collect();
    let bad = on_dir.path().join("cut.parquet");
    let mut w =
        parquet::arrow::ArrowWriter::try_new(std::fs::File::create(&bad).unwrap(), cut[0].schema(), None).unwrap();
    for b in &cut {
        w.write(b).unwrap();
    }
    w.close().unwrap();
    let err = format!("{:#}", dataset::validate_part(&bad, dataset::spec("renders").unwrap()).unwrap_err());
    assert!(
        err.contains("'feature_width'") && err.contains("render.feature_maps") && err.contains("cut.parquet"),
        "{err}"
    );
}

/// The Gaussians of every step of the `gaussians` part, by (episode, step), in file order.
fn all_gaussians(out: &Path) -> Vec<((String, u32), unitedvln::render::splat::Gaussians)> {
    let g_path = part(out, "gaussians");
    let mut all = Vec::new();
    for_each_step(&g_path, "gaussians", |id, step, batch| {
        all.push(((id.to_string(), step), step_gaussians(batch, &g_path, None, id, step)?));
        Ok(())
    })
    .unwrap();
    all
}

fn contexts(out: &Path) -> BTreeMap<(String, u32), StepContext> {
    read_step_context(&part(out, "trajectories"))
        .unwrap()
        .into_iter()
        .map(|s| ((s.episode_id.clone(), s.step), s))
        .collect()
}

#[test]
fn a_stored_feature_map_is_the_splat_of_the_steps_feature_gaussians() {
    let dir = tempfile::tempdir().unwrap();
    let (p, out) = run(dir.path(), "feature_maps = true\nfeature_map_size = 8");
    let cfg = PipelineConfig::load(&p).unwrap();
    let views = read_views(&part(&out, "renders"));
    let gaussians: BTreeMap<_, _> = all_gaussians(&out).into_iter().collect();
    let contexts = contexts(&out);
    // A view of the last step (the largest M_t) and one of the first.
    let last = views.iter().map(|v| v.step).max().unwrap();
    let picks = [views.iter().rposition(|v| v.step == last).unwrap(), 0];
    for &i in &picks {
        let v = &views[i];
        let g = &gaussians[&(v.episode.clone(), v.step)];
        let m = FeatureCloud::read_episode(&part(&out, "feature_cloud"), &v.episode, v.step).unwrap();
        let index = CloudIndex::new(&m);
        let fg = unitedvln::stages::fuse::feature_gaussians(
            g,
            &index,
            cfg.fuse.descriptor_neighbours,
            cfg.fuse.volume.query_radius,
        );
        // The target's pose as the stage draws it, checked against the stored c2w.
        let sc = &contexts[&(v.episode.clone(), v.step)];
        let visited: Vec<[f64; 3]> = contexts
            .range((v.episode.clone(), 0)..=(v.episode.clone(), v.step))
            .map(|(_, s)| s.agent_position)
            .collect();
        let t = &targets(&cfg, sc, &visited)[v.target as usize];
        let pose = t.views.iter().find(|(k, _)| *k == v.view).unwrap().1;
        assert_eq!(pose.to_row_major().to_vec(), v.c2w);
        let cam = SplatCamera::from_pose(&pose, &sc.views[0].2).resized(8);
        let settings = SplatSettings { alpha_max: cfg.render.alpha_max, ..SplatSettings::default() };
        let img = render_views(&fg, &[cam], &settings).pop().unwrap();
        assert_eq!((img.width, img.height, img.channels), (8, 8, D));
        let (map, _, _) = v.map.as_ref().unwrap();
        assert!(&img.colour == map, "row {i}: the stored map is not the splat of the feature Gaussians");
    }
}

/// Writes a `feature_cloud` part in which every Gaussian of every step has three points at
/// its mean (at the first step it appears), whose feature is channel k = (k + 1) × the
/// Gaussian's colour channel k mod 3. Its three nearest points are then its own, at distance
/// 0: its descriptor is that feature exactly.
fn colour_cloud(out: &Path, path: &Path) {
    let spec = dataset::spec("feature_cloud").unwrap();
    let mut writer = PartWriter::create_sized(path, spec, &[("feature", D as i32)], 1 << 14).unwrap();
    let mut seen: HashSet<(String, [u32; 3])> = HashSet::new();
    let (mut ids, mut steps, mut xyz, mut features) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for ((id, step), g) in all_gaussians(out) {
        for (i, mean) in g.means.iter().enumerate() {
            if !seen.insert((id.clone(), mean.map(f32::to_bits))) {
                continue;
            }
            let rgb = &g.features[3 * i..3 * i + 3];
            for _ in 0..3 {
                ids.push(id.clone());
                steps.push(step);
                xyz.push(*mean);
                features.extend((0..D).map(|k| (k + 1) as f32 * rgb[k % 3]));
            }
        }
    }
    let n = ids.len();
    let f = |v: Vec<f32>| -> ArrayRef { Arc::new(Float32Array::from(v)) };
    let u = |v: Vec<u32>| -> ArrayRef { Arc::new(UInt32Array::from(v)) };
    let schema = writer.schema();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ids)),
        u(steps),
        u(vec![0; n]),
        u(vec![0; n]),
        u(vec![0; n]),
        f(xyz.iter().map(|p| p[0]).collect()),
        f(xyz.iter().map(|p| p[1]).collect()),
        f(xyz.iter().map(|p| p[2]).collect()),
        f(vec![1.0; n]),
        f(vec![0.0; n]),
        f(vec![0.1; n]),
        unitedvln::dataset::arrays::fixed_size_list(
            schema.field_with_name("feature").unwrap().data_type(),
            f(features),
        )
        .unwrap(),
    ];
    writer.write(&RecordBatch::try_new(schema, columns).unwrap()).unwrap();
    writer.finish().unwrap();
}

#[test]
fn feature_maps_are_row_major_channel_last_like_the_rgb() {
    // At the camera's own size the feature map's camera is the image's, so with descriptors
    // that are (k + 1) × colour channel k mod 3, pixel (row, col) channel k of the map is
    // (k + 1) × the stored rgb at (row, col, k mod 3): a transposed, flipped or channel-first
    // map does not match.
    let dir = tempfile::tempdir().unwrap();
    let (p, out) = run(dir.path(), "feature_maps = true\nfeature_map_size = 32");
    let cfg = PipelineConfig::load(&p).unwrap();
    let cloud = dir.path().join("colour_cloud.parquet");
    colour_cloud(&out, &cloud);
    let output = dir.path().join("colour_renders.parquet");
    let ctx = ShardContext {
        config: &cfg,
        root: &out,
        shard: 0,
        shards: 1,
        inputs: vec![part(&out, "gaussians"), part(&out, "trajectories"), cloud],
        output: output.clone(),
    };
    RenderStage.run_shard(&ctx).unwrap();
    let views = read_views(&output);
    assert!(!views.is_empty());
    let mut worst = 0f32;
    for (i, v) in views.iter().enumerate() {
        assert_eq!((v.width, v.height), (32, 32));
        let (map, side, width) = v.map.as_ref().unwrap();
        assert_eq!((*side, *width as usize, map.len()), (32, D, 32 * 32 * D));
        for row in 0..32 {
            for col in 0..32 {
                let px = row * 32 + col;
                for k in 0..D {
                    let want = (k + 1) as f32 * v.rgb[3 * px + k % 3];
                    let got = map[px * D + k];
                    let err = (got - want).abs() / (k + 1) as f32;
                    worst = worst.max(err);
                    assert!(err <= 1e-4, "row {i}: pixel ({row}, {col}) channel {k}: {got} vs {want}");
                }
            }
        }
    }
    // The rgb it is compared with is not flat, so the comparison tells layouts apart.
    let v = &views[0];
    let spread =
        v.rgb.iter().copied().fold(f32::NEG_INFINITY, f32::max) - v.rgb.iter().copied().fold(f32::INFINITY, f32::min);
    assert!(spread > 0.2, "rgb spread {spread}");
    // And the layout check itself fails on a transposed map.
    let (map, _, _) = v.map.as_ref().unwrap();
    let transposed_matches =
        (0..32).all(|r| (0..32).all(|c| ((map[(c * 32 + r) * D] - v.rgb[3 * (r * 32 + c)]).abs()) <= 1e-4));
    assert!(!transposed_matches, "a transposed map would pass");
    eprintln!("worst error per unit of channel scale: {worst:e}");
}

#[test]
fn settings_feature_maps_cannot_run_with_fail_before_any_stage_runs() {
    let dir = tempfile::tempdir().unwrap();
    let no_encode = r#"stages = ["episodes", "simulate", "project", "stq", "gaussians", "render"]"#;
    let late_encode = r#"stages = ["episodes", "simulate", "project", "stq", "gaussians", "render", "encode"]"#;
    for (stages, extra, needles) in [
        (no_encode, "feature_maps = true", &["render.feature_maps", "\"encode\""][..]),
        (late_encode, "feature_maps = true", &["render.feature_maps", "after"][..]),
        (STAGES, "feature_maps = true\nfeature_map_size = 0", &["render.feature_map_size", "got 0"][..]),
        (STAGES, "feature_map_size = 0", &["render.feature_map_size"][..]),
    ] {
        let p = common::write_pipeline(dir.path(), "bad.toml", &toml_with(stages, extra));
        let out = dir.path().join("bad-out");
        let o = common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra}: ran");
        for n in needles {
            assert!(err.contains(n), "{stages} {extra}: no {n} in: {err}");
        }
        assert!(!err.contains("Some(") && !err.contains("None"), "{err}");
        assert!(!out.join("episodes").exists(), "{extra}: a stage ran");
    }
    // The descriptor settings are fuse's, checked for render too.
    let toml = toml_with(STAGES, "feature_maps = true").replace("[fuse]\n", "[fuse]\ndescriptor_neighbours = 0\n");
    let p = common::write_pipeline(dir.path(), "bad.toml", &toml);
    let out = dir.path().join("bad-out");
    let o = common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("fuse.descriptor_neighbours"), "{err}");
    assert!(!out.join("episodes").exists());
}
