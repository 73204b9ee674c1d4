//! The embedded simulator: determinism, variety, panorama geometry, episodes, candidates.

mod common;

use nalgebra::{Point3, Vector3};
use unitedvln::geometry::{forward_of, heading_of, pixel_to_world, view_heading, world_to_pixel};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::sim::{self, candidates, render_panorama, House, HouseParams};
use unitedvln::world::simulator::{plan_scene, scene_house};

#[test]
fn same_seed_gives_byte_identical_parquet_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = common::write_pipeline(dir.path(), "tiny.toml", common::TINY);
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", a.to_str().unwrap(), "--threads", "1"]));
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", b.to_str().unwrap(), "--threads", "2"]));
    let (sa, sb) = (common::snapshot(&a), common::snapshot(&b));
    let names = |s: &[(String, Vec<u8>, std::time::SystemTime)]| s.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&sa), names(&sb));
    assert!(sa.iter().filter(|x| x.0.ends_with(".parquet")).count() >= 3);
    for (x, y) in sa.iter().zip(&sb) {
        if x.0.ends_with(".lock") {
            continue;
        }
        assert!(x.1 == y.1, "{} differs between runs", x.0);
    }
}

#[test]
fn different_seeds_give_different_houses() {
    let params = HouseParams::default();
    let a = House::generate(sim::scene_seed(1, 0), &params);
    let b = House::generate(sim::scene_seed(2, 0), &params);
    let a2 = House::generate(sim::scene_seed(1, 0), &params);
    assert_eq!(format!("{:?}", a.rooms), format!("{:?}", a2.rooms), "generation is deterministic");
    assert_ne!(format!("{:?}", a.rooms), format!("{:?}", b.rooms));
    // And they look different from the same pose.
    let cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    let rig = cfg.rig();
    let va = render_panorama(&a.scene, &rig, [0.0, 0.0, 0.0], 0.0);
    let vb = render_panorama(&b.scene, &rig, [0.0, 0.0, 0.0], 0.0);
    assert_ne!(va, vb);
}

#[test]
fn houses_have_rooms_doors_furniture_and_textures() {
    for seed in 0..6u64 {
        let h = House::generate(sim::scene_seed(seed, 0), &HouseParams::default());
        assert!((3..=5).contains(&h.rooms.len()), "seed {seed}: {} rooms", h.rooms.len());
        assert!(h.doors.len() >= h.rooms.len() - 1, "every room reachable through doorways");
        assert!(!h.furniture.is_empty());
        use unitedvln::sim::texture::Pattern;
        assert!(
            h.rooms.iter().all(|r| r.floor.pattern != Pattern::Flat && r.wall.pattern != Pattern::Flat),
            "surfaces are textured"
        );
        // Every room has navigable floor.
        for r in 0..h.rooms.len() {
            assert!(
                h.nav.navigable_cells().iter().any(|&(i, j)| h.nav.room(i, j) == Some(r)),
                "seed {seed}: room {r} unreachable"
            );
        }
    }
}

#[test]
fn panorama_views_turn_clockwise_by_30_degrees() {
    let cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    let rig = cfg.rig();
    let heading = 0.7;
    for v in 0..12u32 {
        let pose = rig.pose([1.0, 0.0, -2.0], heading, v);
        // Optical axis (camera +z) in the world, as a Habitat heading.
        let axis = pose.rotation * Vector3::z();
        assert!(axis.y.abs() < 1e-12, "views are level");
        let h = heading_of(axis.x, axis.z);
        let want = (heading - v as f64 * 30f64.to_radians()).rem_euclid(std::f64::consts::TAU);
        let diff = (h - want).rem_euclid(std::f64::consts::TAU);
        assert!(diff.min(std::f64::consts::TAU - diff) < 1e-9, "view {v}: heading {h}, want {want}");
        assert!((view_heading(heading, v, 12) - want).abs() < 1e-9);
        // Clockwise seen from above (+Y towards the viewer): the cross product of
        // successive axes points down.
        let next = rig.pose([1.0, 0.0, -2.0], heading, v + 1).rotation * Vector3::z();
        assert!(axis.cross(&next).y < 0.0, "view {} is clockwise of view {v}", v + 1);
        // Camera at the configured height.
        assert!((pose.translation.y - 1.25).abs() < 1e-12);
    }
}

/// A point seen right of centre in view i is seen 30° further left in view i+1: with
/// 30° spacing and a 90° field of view neighbouring views share 60°. The rendered depth of
/// view i+1 agrees with view i's depth reprojected into it.
#[test]
fn neighbouring_views_overlap_consistently() {
    let mut cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    cfg.camera.width = 64;
    cfg.camera.height = 64;
    let rig = cfg.rig();
    let house = scene_house(&cfg, 0);
    let ep = &plan_scene(&cfg, 0, &house).unwrap()[0].episode;
    let (pos, heading) = (ep.waypoints[0], ep.headings[0]);
    let views = render_panorama(&house.scene, &rig, pos, heading);
    let intr = rig.intrinsics;
    let (mut checked, mut agree) = (0, 0);
    for v in 0..12u32 {
        let (pa, pb) = (rig.pose(pos, heading, v), rig.pose(pos, heading, (v + 1) % 12));
        let (da, db) = (&views[v as usize].depth, &views[((v + 1) % 12) as usize].depth);
        // Pixels in the right-hand part of view i (more than 30° right of its axis).
        for i in (0..intr.height).step_by(3) {
            for j in 58..intr.width {
                let d = da[(i * intr.width + j) as usize];
                if d <= 0.0 {
                    continue;
                }
                let p = pixel_to_world(&intr, &pa, j, i, d as f64);
                let (u, w, z) = world_to_pixel(&intr, &pb, &p).expect("in front of view i+1");
                // Bearing relative to each view's axis differs by 30°.
                let ba = ((j as f64 + 0.5 - intr.cx) / intr.fx).atan();
                let bb = ((u - intr.cx) / intr.fx).atan();
                assert!((ba - bb - 30f64.to_radians()).abs() < 1e-6, "bearing shifts by 30°");
                assert!(u < j as f64 + 0.5, "the point moves left in the next view");
                assert!(u >= 0.0 && u < intr.width as f64 && w >= 0.0 && w < intr.height as f64);
                let (ju, iw) = (u.floor() as u32, w.floor() as u32);
                let rendered = db[(iw * intr.width + ju) as usize] as f64;
                checked += 1;
                if (rendered - z).abs() < 0.05 * z {
                    agree += 1;
                }
            }
        }
    }
    assert!(checked > 500);
    // Disagreement only where the nearest pixel straddles a depth edge.
    assert!(agree as f64 >= 0.9 * checked as f64, "{agree}/{checked} reprojected depths agree");
}

#[test]
fn episodes_cross_rooms_with_valid_waypoints() {
    let mut cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    cfg.simulator.episodes_per_scene = 4;
    cfg.simulator.max_steps = 10;
    for k in 0..3 {
        let house = scene_house(&cfg, k);
        for e in plan_scene(&cfg, k, &house).unwrap() {
            let ep = &e.episode;
            assert!(ep.rooms.len() >= 2, "{}: passes {} rooms", e.episode_id, ep.rooms.len());
            assert!(ep.waypoints.len() >= 2 && ep.waypoints.len() <= 10);
            for w in ep.waypoints.windows(2) {
                let d = ((w[1][0] - w[0][0]).powi(2) + (w[1][2] - w[0][2]).powi(2)).sqrt();
                assert!((0.25 - 1e-9..=3.0 + 1e-9).contains(&d), "{}: spacing {d}", e.episode_id);
                assert!(
                    house.nav.line_of_sight((w[0][0], w[0][2]), (w[1][0], w[1][2])),
                    "straight moves stay navigable"
                );
            }
            assert!(ep.instruction.starts_with(char::is_uppercase) && ep.instruction.ends_with('.'));
            assert!(ep.instruction.contains("stop"), "{}", ep.instruction);
            assert!(ep.instruction.contains("doorway"), "crossing rooms means a doorway: {}", ep.instruction);
        }
    }
}

#[test]
fn candidates_are_navigable_and_within_range() {
    let cfg = PipelineConfig::parse(common::TINY, "tiny").unwrap();
    let house = scene_house(&cfg, 0);
    let ep = &plan_scene(&cfg, 0, &house).unwrap()[0].episode;
    for (w, &h) in ep.waypoints.iter().zip(&ep.headings) {
        let cands = candidates(&house.nav, *w, h, 0.25, 3.0);
        assert!(!cands.is_empty() && cands.len() <= 5);
        for c in &cands {
            assert!((0.25..=3.0).contains(&c.distance));
            assert!(house.nav.is_navigable_at(c.position[0], c.position[2]));
            // Angle is clockwise of the heading: the same sense as the views.
            let (fx, fz) = forward_of(h - c.angle);
            let p = Point3::new(w[0] + c.distance * fx, 0.0, w[2] + c.distance * fz);
            assert!((p.x - c.position[0]).abs() < 1e-9 && (p.z - c.position[2]).abs() < 1e-9);
        }
    }
}
