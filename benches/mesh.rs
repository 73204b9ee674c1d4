//! Ray casting a 12-view 224² panorama on a mesh of over a million triangles: the default
//! house exported as PLY with its patterned faces tessellated into 4 cm cells.
//!
//! Also writes the mesh (`mesh.ply`) and the panorama's rays (`rays.f32`: N × 6 float32,
//! origin then direction) under target/mesh-bench/, for `tools/embree_bench.py` to time
//! open3d's Embree `RaycastingScene` on the same mesh and rays.
//! Run with `cargo bench --bench mesh`.

use std::time::Instant;

use unitedvln::pipeline::PipelineConfig;
use unitedvln::world::mesh::export::{ply_bytes, ExportOptions};
use unitedvln::world::mesh::{MeshOptions, MeshScene};
use unitedvln::world::simulator::{plan_scene, scene_house};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let rig = cfg.rig();
    let house = scene_house(&cfg, 0);
    let ep = plan_scene(&cfg, 0, &house).unwrap().remove(0).episode;
    let (pos, heading) = (ep.waypoints[0], ep.headings[0]);

    let out = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/target/mesh-bench"));
    std::fs::create_dir_all(out).unwrap();
    let options = ExportOptions { ply_cell: 0.04, ..ExportOptions::default() };
    let ply = out.join("mesh.ply");
    std::fs::write(&ply, ply_bytes(&house.scene, &options).unwrap()).unwrap();

    let t = Instant::now();
    let mesh = MeshScene::load(&ply, &MeshOptions::default()).unwrap();
    let load = t.elapsed().as_secs_f64();
    println!(
        "mesh: {} triangles, {} BVH nodes, PLY read + BVH build {:.2} s",
        mesh.triangle_count(),
        mesh.bvh_nodes(),
        load
    );
    assert!(mesh.triangle_count() >= 1_000_000, "the bench needs a mesh of a million triangles or more");

    // The same rays as the renderer, written for the Embree comparison.
    let intr = rig.intrinsics;
    let mut rays: Vec<u8> = Vec::new();
    for v in 0..rig.views {
        let pose = rig.pose(pos, heading, v);
        let o = pose.translation;
        for i in 0..intr.height {
            for j in 0..intr.width {
                let d = pose.rotation * intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
                for x in [o.x, o.y, o.z, d.x, d.y, d.z] {
                    rays.extend_from_slice(&(x as f32).to_le_bytes());
                }
            }
        }
    }
    std::fs::write(out.join("rays.f32"), &rays).unwrap();
    let n_rays = rays.len() / 24;

    let threads = rayon::current_num_threads();
    for n in [1, threads] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
        let runs = 5;
        let times: Vec<f64> = (0..runs)
            .map(|_| {
                let t = Instant::now();
                let views: Vec<_> = (0..rig.views)
                    .map(|v| pool.install(|| mesh.render_view(&rig.pose(pos, heading, v), &intr, rig.max_depth)))
                    .collect();
                std::hint::black_box(views);
                t.elapsed().as_secs_f64()
            })
            .collect();
        let m = median(times);
        println!(
            "panorama 12 x {}x{} on {n} thread(s): median {:.1} ms, {:.2} Mrays/s",
            intr.width,
            intr.height,
            m * 1e3,
            n_rays as f64 / m / 1e6
        );
    }
    println!("wrote {} and {} ({n_rays} rays)", ply.display(), out.join("rays.f32").display());
}
