//! End to end on the tiny pipeline: splatting a step's Gaussians at the exact pose of one of
//! that step's recorded views reproduces the recording; the quality table agrees with
//! recomputed metrics; the splat CLI and the report run on the outputs.

mod common;

use unitedvln::dataset::trajectories::decode_views;
use unitedvln::dataset::{open_part, spec};
use unitedvln::metrics::psnr;
use unitedvln::render::splat::{files, render_view, SplatCamera, SplatSettings};

/// Every view of a trajectories part.
fn read_views(traj: &std::path::Path) -> Vec<unitedvln::dataset::trajectories::ViewRow> {
    let mut rows = Vec::new();
    for b in open_part(traj, spec("trajectories").unwrap(), 4096).unwrap() {
        rows.extend(decode_views(&b.unwrap(), traj, 0).unwrap());
    }
    rows
}

fn run_tiny(dir: &std::path::Path) -> std::path::PathBuf {
    let p = common::write_pipeline(dir, "tiny.toml", common::TINY);
    let out = dir.join("out");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    out
}

/// The thresholds, measured on this pipeline (32×32 views, STQ keeping the densest 10% plus
/// peaks, analytic isotropic Gaussians of opacity 0.9): recorded views score 17.5 dB on
/// average (the worst 10.0 dB, a view the sparse primitives cover only in part), and the
/// same renders scored against the view half a turn away average 13.7 dB (the walls of a
/// room share colours). Keeping every point instead of sampling gives 22.5 dB: the gap is
/// STQ's sparsity at 32×32, not the renderer, which the gsplat fixtures check exactly.
/// A render that reproduces its view must reach 15 dB on average and beat the wrong view
/// by 2.5 dB; a projection or pose bug drops it to the wrong-view level.
const MIN_MEAN_PSNR_DB: f64 = 15.0;
const MIN_MARGIN_DB: f64 = 2.5;

#[test]
fn rendering_at_a_recorded_pose_reproduces_the_view() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_tiny(dir.path());
    let traj = out.join("trajectories/part-00000-of-00001.parquet");
    let gauss = out.join("gaussians/part-00000-of-00001.parquet");
    let rows = read_views(&traj);
    let settings = SplatSettings::default();
    let (mut right, mut wrong) = (Vec::new(), Vec::new());
    for step in [0u32, 2, 5] {
        let g = files::load_gaussians(&gauss, Some(&rows[0].episode_id), Some(step)).unwrap();
        let views: Vec<_> = rows.iter().filter(|r| r.step == step).collect();
        assert_eq!(views.len(), 12);
        for (k, v) in views.iter().enumerate() {
            let img = render_view(&g, &SplatCamera::from_pose(&v.pose, &v.intrinsics), &settings);
            let truth: Vec<f32> = v.rgb.iter().map(|&c| c as f32 / 255.0).collect();
            right.push(psnr(&img.colour, &truth));
            // The same render against another view's recording (half a turn away).
            let other: Vec<f32> = views[(k + 6) % 12].rgb.iter().map(|&c| c as f32 / 255.0).collect();
            wrong.push(psnr(&img.colour, &other));
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (r, w) = (mean(&right), mean(&wrong));
    eprintln!(
        "recorded poses: mean {r:.2} dB (worst {:.2}); against the wrong view: mean {w:.2} dB",
        right.iter().cloned().fold(f64::INFINITY, f64::min)
    );
    assert!(r >= MIN_MEAN_PSNR_DB, "recorded views render at {r:.2} dB on average");
    assert!(r - w >= MIN_MARGIN_DB, "right {r:.2} dB vs wrong {w:.2} dB");
}

#[test]
fn quality_table_matches_recomputed_metrics_and_report_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_tiny(dir.path());
    let q = out.join("quality/part-00000-of-00001.parquet");
    let r = out.join("renders/part-00000-of-00001.parquet");
    use arrow::array::{Array, Float32Array, ListArray, UInt8Array};
    let qb: Vec<_> = open_part(&q, spec("quality").unwrap(), 1 << 16).unwrap().map(|b| b.unwrap()).collect();
    let rb: Vec<_> = open_part(&r, spec("renders").unwrap(), 1 << 16).unwrap().map(|b| b.unwrap()).collect();
    let (qb, rb) = (&qb[0], &rb[0]);
    assert_eq!(qb.num_rows(), rb.num_rows());
    assert!(qb.num_rows() > 0);
    let psnr_col = qb.column_by_name("psnr").unwrap().as_any().downcast_ref::<Float32Array>().unwrap();
    let rgb = rb.column_by_name("rgb").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
    let gt = rb.column_by_name("gt_rgb").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
    for i in (0..qb.num_rows()).step_by(7) {
        let a = rgb.value(i);
        let a = a.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
        let b = gt.value(i);
        let b: Vec<f32> =
            b.as_any().downcast_ref::<UInt8Array>().unwrap().values().iter().map(|&v| v as f32 / 255.0).collect();
        assert!((psnr(&a, &b) as f32 - psnr_col.value(i)).abs() < 1e-3);
    }
    // How far each view looks: the median of its valid ground-truth depths.
    let gd = rb.column_by_name("gt_depth").unwrap().as_any().downcast_ref::<ListArray>().unwrap();
    let med = qb.column_by_name("gt_depth_median").unwrap().as_any().downcast_ref::<Float32Array>().unwrap();
    for i in (0..qb.num_rows()).step_by(5) {
        let d = gd.value(i);
        let mut d: Vec<f32> =
            d.as_any().downcast_ref::<Float32Array>().unwrap().values().iter().copied().filter(|v| *v > 0.0).collect();
        d.sort_by(|a, b| a.total_cmp(b));
        assert_eq!(med.value(i), d[(d.len() - 1) / 2], "row {i}");
    }
    // Timing is off by default: render_ms is null, so reruns are byte-identical.
    assert_eq!(qb.column_by_name("render_ms").unwrap().null_count(), qb.num_rows());

    let o = common::unitedvln(&[
        "report",
        out.to_str().unwrap(),
        "--worst",
        "3",
        "--gallery",
        dir.path().join("g").to_str().unwrap(),
        "--gallery-views",
        "2",
    ]);
    common::ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("By scene and split") && text.contains("psnr_mean") && text.contains("Worst 3 views"),
        "{text}"
    );
    assert!(text.contains("By ground-truth depth") && text.contains("gt_depth_median"), "{text}");
    let html = std::fs::read_to_string(dir.path().join("g/index.html")).unwrap();
    assert_eq!(html.matches("<img").count(), 6, "2 best, 2 median and 2 worst views");
    // The median views are the two closest to the median PSNR.
    let mut all: Vec<f32> = psnr_col.values().iter().copied().filter(|v| v.is_finite()).collect();
    all.sort_by(|a, b| a.total_cmp(b));
    let m = (all[(all.len() - 1) / 2] + all[all.len() / 2]) / 2.0;
    let mut gaps: Vec<f32> = all.iter().map(|v| (v - m).abs()).collect();
    gaps.sort_by(|a, b| a.total_cmp(b));
    let shown: Vec<f32> = html
        .lines()
        .filter(|l| l.starts_with("<tr><td>median"))
        .map(|l| l.split("</td><td>").nth(5).unwrap().parse::<f32>().unwrap())
        .collect();
    assert_eq!(shown.len(), 2, "{html}");
    for s in shown {
        assert!((s - m).abs() <= gaps[1] + 0.01, "median example {s} dB, median {m} dB");
    }
    let pngs = std::fs::read_dir(dir.path().join("g"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "png"))
        .count();
    assert_eq!(pngs, 6);
}

#[test]
fn splat_cli_renders_given_cameras() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_tiny(dir.path());
    let gauss = out.join("gaussians/part-00000-of-00001.parquet");
    let traj = out.join("trajectories/part-00000-of-00001.parquet");
    let rows = read_views(&traj);
    let v = rows.iter().find(|r| r.step == 1 && r.view == 3).unwrap();
    let m: Vec<f64> = v.pose.to_row_major().iter().map(|&x| x as f64).collect();
    let cams = serde_json::json!({
        "convention": "camera_to_world", "frame": "opencv",
        "cameras": [{"width": 32, "height": 32, "fx": v.intrinsics.fx, "fy": v.intrinsics.fy, "cx": 16.0, "cy": 16.0, "matrix": m}]
    });
    let cpath = dir.path().join("cams.json");
    std::fs::write(&cpath, cams.to_string()).unwrap();
    let sdir = dir.path().join("splat");
    let o = common::unitedvln(&[
        "splat",
        "--gaussians",
        gauss.to_str().unwrap(),
        "--cameras",
        cpath.to_str().unwrap(),
        "--out",
        sdir.to_str().unwrap(),
        "--episode",
        &v.episode_id,
        "--step",
        "1",
    ]);
    common::ok(&o);
    assert!(sdir.join("view-000.png").exists());
    // The raw floats equal the library's render of the same camera.
    let g = files::load_gaussians(&gauss, Some(&v.episode_id), Some(1)).unwrap();
    let want = render_view(&g, &files::load_cameras(&cpath).unwrap()[0], &SplatSettings::default());
    let b: Vec<_> =
        open_part(&sdir.join("splat.parquet"), spec("splat_views").unwrap(), 16).unwrap().map(|b| b.unwrap()).collect();
    use arrow::array::{Array, Float32Array, ListArray};
    let colour = b[0].column_by_name("rgb").unwrap().as_any().downcast_ref::<ListArray>().unwrap().value(0);
    let colour = colour.as_any().downcast_ref::<Float32Array>().unwrap();
    assert_eq!(colour.values().to_vec(), want.colour);

    // A world-to-camera file of the same camera gives the same image.
    let w2c = v.pose.matrix().try_inverse().unwrap();
    let m2: Vec<f64> = (0..16).map(|k| w2c[(k / 4, k % 4)]).collect();
    let cams2 = serde_json::json!({"convention": "world_to_camera", "frame": "opencv", "cameras": [{"width": 32, "height": 32, "fx": v.intrinsics.fx, "fy": v.intrinsics.fy, "cx": 16.0, "cy": 16.0, "matrix": m2}]});
    let c2 = dir.path().join("cams2.json");
    std::fs::write(&c2, cams2.to_string()).unwrap();
    let img2 = render_view(&g, &files::load_cameras(&c2).unwrap()[0], &SplatSettings::default());
    let diff = img2.colour.iter().zip(&want.colour).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(diff < 1e-4, "{diff}");

    // A bad cameras file is refused naming the field.
    std::fs::write(&c2, r#"{"convention": "camera_to_world", "frame": "opencv", "cameras": [{"width": 32, "height": 32, "fx": 10, "fy": 10, "cx": 16, "cy": 16, "matrix": [1, 0, 0]}]}"#).unwrap();
    let o = common::unitedvln(&[
        "splat",
        "--gaussians",
        gauss.to_str().unwrap(),
        "--cameras",
        c2.to_str().unwrap(),
        "--out",
        dir.path().join("bad").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cameras[0].matrix"));
}
