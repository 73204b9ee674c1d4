//! Ray casting one 12-view 224² panorama of a default house on one core: the BVH against
//! the linear scan over every object (the baseline), in the same run.
//! Run with `make bench`; results go to BENCHMARKS.md.

use std::time::Instant;

use unitedvln::geometry::Pose;
use unitedvln::pipeline::PipelineConfig;
use unitedvln::sim::{render_panorama, Rig, Scene};
use unitedvln::world::simulator::{plan_scene, scene_house};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Hit tests for every camera ray of the panorama, with the BVH or (the baseline) testing
/// every object for every ray.
fn panorama_hits(scene: &Scene, rig: &Rig, pos: [f64; 3], heading: f64, linear: bool) -> u64 {
    let intr = rig.intrinsics;
    let mut hits = 0;
    for v in 0..rig.views {
        let pose: Pose = rig.pose(pos, heading, v);
        let o = pose.translation;
        for i in 0..intr.height {
            for j in 0..intr.width {
                let d = pose.rotation * intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
                let (o, d) = ([o.x, o.y, o.z], [d.x, d.y, d.z]);
                let hit =
                    if linear { scene.intersect_linear(o, d, 1e-6, 16.0) } else { scene.intersect(o, d, 1e-6, 16.0) };
                if hit.is_some() {
                    hits += 1;
                }
            }
        }
    }
    hits
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let rig = cfg.rig();
    let house = scene_house(&cfg, 0);
    let ep = plan_scene(&cfg, 0, &house).unwrap().remove(0).episode;
    let (pos, heading) = (ep.waypoints[0], ep.headings[0]);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let runs = 7;
    let bvh: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            let views = pool.install(|| render_panorama(&house.scene, &rig, pos, heading));
            std::hint::black_box(views);
            t.elapsed().as_secs_f64()
        })
        .collect();
    let hits = |linear: bool| -> Vec<f64> {
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(panorama_hits(&house.scene, &rig, pos, heading, linear));
                t.elapsed().as_secs_f64()
            })
            .collect()
    };
    let (b, hb, hl) = (median(bvh), median(hits(false)), median(hits(true)));
    println!(
        "scene: {} objects; panorama {} views x {}x{}",
        house.scene.objects.len(),
        rig.views,
        rig.intrinsics.width,
        rig.intrinsics.height
    );
    println!("render_panorama (BVH, shaded RGB-D), 1 thread: median {b:.3} s over {runs} runs");
    println!("hit tests only, BVH: median {hb:.3} s; baseline linear scan: median {hl:.3} s; ratio {:.1}x", hl / hb);
}
