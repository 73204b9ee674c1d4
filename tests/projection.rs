//! Projection (paper Eq. 1) against closed forms: round trips through the stored f32
//! representation, a plane at a known distance, and a box of known size.

use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use unitedvln::dataset::trajectories::ViewRow;
use unitedvln::geometry::{world_to_pixel, Intrinsics, Pose};
use unitedvln::sim::texture::Material;
use unitedvln::sim::{render_view, Object, Scene, Shape};
use unitedvln::stages::project::project_view;

fn random_pose(rng: &mut ChaCha8Rng) -> Pose {
    let axis = Unit::new_normalize(Vector3::new(
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    ));
    let rot = Rotation3::from_axis_angle(&axis, rng.random_range(-3.1..3.1));
    let t = Vector3::new(rng.random_range(-20.0..20.0), rng.random_range(-3.0..3.0), rng.random_range(-20.0..20.0));
    // Store and read back as the trajectories dataset does (row-major f32).
    Pose::from_row_major(&Pose::new(rot, t).to_row_major())
}

fn random_view(rng: &mut ChaCha8Rng, intr: Intrinsics) -> ViewRow {
    let n = (intr.width * intr.height) as usize;
    let depth: Vec<f32> = (0..n).map(|_| rng.random_range(0.1..10.0)).collect();
    ViewRow {
        episode_id: "e".into(),
        step: 0,
        view: 0,
        pose: random_pose(rng),
        intrinsics: intr,
        rgb: vec![128; 3 * n],
        depth,
    }
}

fn check_round_trip(intr: Intrinsics, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..8 {
        let v = random_view(&mut rng, intr);
        let (points, invalid) = project_view(&v, 10.0);
        assert_eq!(invalid, 0);
        assert_eq!(points.len(), (intr.width * intr.height) as usize);
        let mut k = 0;
        for i in 0..intr.height {
            for j in 0..intr.width {
                // The stored point is f32, as in the point_cloud dataset.
                let p = points.xyz[k];
                let p = Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let (u, w, d) = world_to_pixel(&intr, &v.pose, &p).expect("in front");
                let d_true = v.depth[k] as f64;
                assert!((u - (j as f64 + 0.5)).abs() <= 1e-3, "u {u} for pixel column {j}");
                assert!((w - (i as f64 + 0.5)).abs() <= 1e-3, "v {w} for pixel row {i}");
                assert!(((d - d_true) / d_true).abs() <= 1e-4, "depth {d} vs {d_true}");
                k += 1;
            }
        }
    }
}

#[test]
fn round_trip_random_intrinsics_non_square() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for s in 0..4 {
        let (w, h) = (rng.random_range(16..80), rng.random_range(16..80));
        let intr = Intrinsics {
            fx: rng.random_range(20.0..120.0),
            fy: rng.random_range(20.0..120.0),
            cx: w as f64 * rng.random_range(0.3..0.7),
            cy: h as f64 * rng.random_range(0.3..0.7),
            width: w,
            height: h,
        };
        check_round_trip(intr, 100 + s);
    }
}

#[test]
fn round_trip_rxr_hfov_79() {
    let intr = Intrinsics::from_hfov(64, 48, 79.0);
    assert!((intr.hfov_deg() - 79.0).abs() < 1e-9);
    check_round_trip(intr, 7);
}

#[test]
fn invalid_depth_is_skipped_and_counted() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut v = random_view(&mut rng, Intrinsics::from_hfov(8, 4, 90.0));
    v.depth[0] = 0.0;
    v.depth[1] = f32::NAN;
    v.depth[2] = f32::INFINITY;
    v.depth[3] = f32::NEG_INFINITY;
    v.depth[4] = 10.5;
    v.depth[5] = -1.0;
    let (points, invalid) = project_view(&v, 10.0);
    assert_eq!(invalid, 6);
    assert_eq!(points.len(), 32 - 6);
}

fn one_box_scene(min: [f64; 3], max: [f64; 3]) -> Scene {
    Scene::new(
        vec![Object { shape: Shape::Box { min, max }, material: Material::flat([0.8, 0.6, 0.4]) }],
        [0.0, 0.0, 1.0],
        0.5,
    )
}

#[test]
fn camera_facing_a_plane_gives_points_on_it() {
    // A wall whose face is the plane z = -3, seen by a camera at the origin looking along -Z
    // (heading 0), and by cameras rotated about that axis.
    let scene = one_box_scene([-50.0, -50.0, -3.5], [50.0, 50.0, -3.0]);
    let intr = Intrinsics::from_hfov(48, 32, 90.0);
    for roll in [0.0, 0.4, -1.1] {
        let mut pose = Pose::from_heading(Vector3::new(0.0, 1.25, 0.0), 0.0);
        pose.rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), roll) * pose.rotation;
        let view = render_view(&scene, &pose, &intr, 10.0);
        assert!(
            view.depth.iter().all(|&d| (d - 3.0).abs() < 1e-5),
            "planar depth of a fronto-parallel plane is its distance"
        );
        let row = ViewRow {
            episode_id: "e".into(),
            step: 0,
            view: 0,
            pose,
            intrinsics: intr,
            rgb: view.rgb,
            depth: view.depth,
        };
        let (points, invalid) = project_view(&row, 10.0);
        assert_eq!(invalid, 0);
        for p in &points.xyz {
            assert!((p[2] as f64 + 3.0).abs() <= 1e-5, "point {p:?} is off the plane z = -3");
        }
    }
}

/// Nearest intersection of a ray with the six face rectangles of a box, written face by
/// face (independent of the slab test the ray caster uses).
fn analytic_box_depth(o: Vector3<f64>, d: Vector3<f64>, min: [f64; 3], max: [f64; 3]) -> Option<f64> {
    let mut best: Option<f64> = None;
    for axis in 0..3 {
        for plane in [min[axis], max[axis]] {
            if d[axis] == 0.0 {
                continue;
            }
            let t = (plane - o[axis]) / d[axis];
            if t <= 0.0 {
                continue;
            }
            let p = o + d * t;
            let inside = (0..3).filter(|&a| a != axis).all(|a| p[a] >= min[a] - 1e-12 && p[a] <= max[a] + 1e-12);
            if inside && best.is_none_or(|b| t < b) {
                best = Some(t);
            }
        }
    }
    best
}

#[test]
fn ray_cast_box_matches_analytic_intersection() {
    let (min, max) = ([-0.6, 0.0, -4.0], [0.9, 1.7, -2.5]);
    let scene = one_box_scene(min, max);
    let intr = Intrinsics::from_hfov(64, 48, 79.0);
    // Off to the side and above, so the front, a side and the top are all visible.
    let pose = Pose::from_heading(Vector3::new(1.8, 2.4, 0.5), 0.35);
    let view = render_view(&scene, &pose, &intr, 10.0);
    let (mut hits, mut misses) = (0, 0);
    for i in 0..intr.height {
        for j in 0..intr.width {
            let dir = pose.rotation * intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
            let d = view.depth[(i * intr.width + j) as usize] as f64;
            match analytic_box_depth(pose.translation, dir, min, max) {
                // The direction has camera z = 1, so t is the planar depth.
                Some(t) => {
                    assert!((d - t).abs() <= 1e-5 * t.max(1.0), "pixel ({j}, {i}): depth {d}, analytic {t}");
                    hits += 1;
                }
                None => {
                    assert_eq!(d, 0.0, "pixel ({j}, {i}) should see nothing");
                    misses += 1;
                }
            }
        }
    }
    assert!(hits > 300 && misses > 300, "the box should fill part of the view ({hits} hits, {misses} misses)");
}
