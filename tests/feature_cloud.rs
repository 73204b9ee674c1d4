//! Feature cloud geometry (supp. A.1) against closed forms, and the encode/targets stages
//! on the tiny pipeline.

mod common;

use nalgebra::{Point3, Vector3};
use unitedvln::dataset::trajectories::ViewRow;
use unitedvln::encoder::ClipConfig;
use unitedvln::geometry::{Intrinsics, Pose};
use unitedvln::stages::encode::patch_points;

fn view(w: u32, h: u32, hfov: f64, depth: impl Fn(u32, u32) -> f32) -> ViewRow {
    let intr = Intrinsics::from_hfov(w, h, hfov);
    let mut d = Vec::new();
    for i in 0..h {
        for j in 0..w {
            d.push(depth(j, i));
        }
    }
    ViewRow {
        episode_id: "e".into(),
        step: 0,
        view: 0,
        pose: Pose::from_heading(Vector3::new(0.7, 1.25, -1.3), 0.9),
        intrinsics: intr,
        rgb: vec![0; (w * h * 3) as usize],
        depth: d,
    }
}

#[test]
fn patches_lie_on_their_rays_with_the_stated_scale_and_direction() {
    let cfg = ClipConfig::default();
    // Depth varies across the image so the median matters; one patch has no valid depth.
    let v = view(224, 224, 79.0, |j, i| if j < 16 && i < 16 { 0.0 } else { 1.0 + 0.01 * j as f32 + 0.002 * i as f32 });
    let pts = patch_points(&v, &cfg, 10.0);
    assert_eq!(pts.len(), 14 * 14 - 1, "the patch without depth is skipped");
    let intr = v.intrinsics;
    for p in &pts {
        // Patch centre pixel (a 224 view needs no resize or crop).
        let (u, w) = (p.col as f64 * 16.0 + 8.0, p.row as f64 * 16.0 + 8.0);
        // Median of the patch's depths, computed directly.
        let mut ds: Vec<f64> = (0..16)
            .flat_map(|a| (0..16).map(move |b| (a, b)))
            .map(|(a, b)| {
                let (j, i) = (p.col * 16 + b, p.row * 16 + a);
                1.0 + 0.01 * j as f64 + 0.002 * i as f64
            })
            .collect();
        ds.sort_by(|a, b| a.total_cmp(b));
        let median = 0.5 * (ds[127] + ds[128]);
        assert!((p.depth - median).abs() < 1e-5, "median depth");
        // On the ray through the centre, at that planar depth.
        let cam = v.pose.world_to_camera(&Point3::from(p.xyz));
        assert!((cam.z - p.depth).abs() < 1e-9);
        assert!(
            (intr.fx * cam.x / cam.z + intr.cx - u).abs() < 1e-6
                && (intr.fy * cam.y / cam.z + intr.cy - w).abs() < 1e-6
        );
        // s = tan(HFOV/2) · d / W′.
        assert!((p.scale - (79f64.to_radians() / 2.0).tan() * p.depth / 14.0).abs() < 1e-9);
        // θ: the view's heading turned right by the column's bearing (level camera).
        let bearing = ((u - intr.cx) / intr.fx).atan();
        let want = (0.9 - bearing).rem_euclid(std::f64::consts::TAU);
        let diff = (p.theta - want).rem_euclid(std::f64::consts::TAU);
        assert!(diff.min(std::f64::consts::TAU - diff) < 1e-9, "theta {} vs {want}", p.theta);
    }
}

#[test]
fn non_square_views_map_patches_through_the_resize_and_crop() {
    let cfg = ClipConfig::default();
    // 448 × 224: resized to 448 × 224 (short side already 224), centre crop keeps columns 112..336.
    let v = view(448, 224, 90.0, |j, _| 2.0 + 0.001 * j as f32);
    let pts = patch_points(&v, &cfg, 10.0);
    assert_eq!(pts.len(), 196);
    let first = pts.iter().find(|p| p.row == 0 && p.col == 0).unwrap();
    let cam = v.pose.world_to_camera(&Point3::from(first.xyz));
    let u = v.intrinsics.fx * cam.x / cam.z + v.intrinsics.cx;
    assert!((u - (112.0 + 8.0)).abs() < 1e-6, "patch (0, 0) is centred at column 120, got {u}");
}

#[test]
fn encode_and_targets_run_on_the_tiny_pipeline() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let out = dir.path().join("out");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    let fc = unitedvln::pipeline::manifest::Manifest::read(&out.join("feature_cloud")).unwrap().unwrap();
    let e = fc.part(0, 1).unwrap();
    assert_eq!(
        e.stats["patches"] + e.stats["patches_without_depth"],
        72 * 196,
        "every patch of every view is accounted for"
    );
    assert!(fc.config["weights"]["random_seed"].is_u64(), "the manifest records random weights: {}", fc.config);
    let ct = unitedvln::pipeline::manifest::Manifest::read(&out.join("clip_targets")).unwrap().unwrap();
    let r = unitedvln::pipeline::manifest::Manifest::read(&out.join("renders")).unwrap().unwrap();
    assert_eq!(ct.part(0, 1).unwrap().info.rows, r.part(0, 1).unwrap().info.rows, "one target per rendered view");
}
