//! Ray casting a 12-view 224² panorama on a mesh of over a million triangles: the default
//! house exported as PLY with its patterned faces tessellated into 4 cm cells.
//!
//! Two timings per thread count: `cast` is the nearest hit of every ray and nothing else (what
//! `tools/embree_bench.py` times for Embree), `render` is `MeshScene::render_view` (the cast
//! plus colour lookup and the depth image).
//!
//! Also writes the mesh (`mesh.ply`) and the panorama's rays (`rays.f32`: N × 6 float32,
//! origin then direction) under target/mesh-bench/, for `tools/embree_bench.py` to time
//! open3d's Embree `RaycastingScene` on the same mesh and rays, and the rendered panorama
//! (`panorama.bin`: per view the RGB bytes then the depth as little-endian f32) with an FNV-1a
//! digest, so that two versions of the ray caster can be compared pixel for pixel.
//! Run with `cargo bench --bench mesh`; `MESH_BENCH_THREADS=1,2` picks the thread counts and
//! `MESH_BENCH_RUNS` the number of timed runs (5).

use std::time::Instant;

use rayon::prelude::*;
use unitedvln::pipeline::PipelineConfig;
use unitedvln::world::mesh::export::{ply_bytes, ExportOptions};
use unitedvln::world::mesh::{MeshOptions, MeshScene};
use unitedvln::world::simulator::{plan_scene, scene_house};

/// (median, minimum): on a shared machine the minimum shows the code's speed with the least
/// interference, the median what a run gets.
fn median_min(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[0])
}

/// CPU time of the calling thread in seconds, from Linux's schedstat (0 elsewhere).
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0.0, |ns| ns as f64 * 1e-9)
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf29ce484222325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x100000001b3))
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

    // The same rays as the renderer (origin, direction in f64), and as f32 for Embree.
    let intr = rig.intrinsics;
    let mut rays64: Vec<([f64; 3], [f64; 3])> = Vec::new();
    let mut rays: Vec<u8> = Vec::new();
    for v in 0..rig.views {
        let pose = rig.pose(pos, heading, v);
        let o = pose.translation;
        for i in 0..intr.height {
            for j in 0..intr.width {
                let d = pose.rotation * intr.ray_direction(j as f64 + 0.5, i as f64 + 0.5);
                rays64.push(([o.x, o.y, o.z], [d.x, d.y, d.z]));
                for x in [o.x, o.y, o.z, d.x, d.y, d.z] {
                    rays.extend_from_slice(&(x as f32).to_le_bytes());
                }
            }
        }
    }
    std::fs::write(out.join("rays.f32"), &rays).unwrap();
    let n_rays = rays64.len();
    let t_max = rig.max_depth * 1.5 + 1.0;

    let threads: Vec<usize> = match std::env::var("MESH_BENCH_THREADS") {
        Ok(s) => s.split(',').map(|n| n.trim().parse().expect("MESH_BENCH_THREADS: thread counts")).collect(),
        Err(_) => vec![1, rayon::current_num_threads()],
    };
    let runs: usize = std::env::var("MESH_BENCH_RUNS").map_or(5, |s| s.parse().expect("MESH_BENCH_RUNS: a count"));
    for n in threads {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
        let mut hits = 0;
        // CPU time of the pool's threads: on a machine shared with other work, wall time
        // includes the time they waited for a core.
        let pool_cpu = || pool.broadcast(|_| thread_cpu()).iter().sum::<f64>();
        let (mut cast, mut cast_cpu) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            let (t, cpu) = (Instant::now(), pool_cpu());
            hits = pool.install(|| {
                rays64
                    .par_chunks(224)
                    .map(|c| c.iter().filter(|(o, d)| mesh.intersect(*o, *d, 1e-6, t_max).is_some()).count())
                    .sum::<usize>()
            });
            cast.push(t.elapsed().as_secs_f64());
            cast_cpu.push(pool_cpu() - cpu);
        }
        let (mut render, mut render_cpu) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            let (t, cpu) = (Instant::now(), pool_cpu());
            let views: Vec<_> = (0..rig.views)
                .map(|v| pool.install(|| mesh.render_view(&rig.pose(pos, heading, v), &intr, rig.max_depth)))
                .collect();
            std::hint::black_box(views);
            render.push(t.elapsed().as_secs_f64());
            render_cpu.push(pool_cpu() - cpu);
        }
        for (what, times, cpu) in [("cast  ", cast, cast_cpu), ("render", render, render_cpu)] {
            let (m, min) = median_min(times);
            println!(
                "{what} panorama 12 x {}x{} on {n} thread(s): median {:.1} ms (min {:.1}) of {runs}, {:.2} Mrays/s, \
                 CPU median {:.1} ms",
                intr.width,
                intr.height,
                m * 1e3,
                min * 1e3,
                n_rays as f64 / m / 1e6,
                median_min(cpu).0 * 1e3
            );
        }
        println!("{hits} of {n_rays} rays hit within t < {t_max}");
    }

    let mut image = Vec::new();
    for v in 0..rig.views {
        let view = mesh.render_view(&rig.pose(pos, heading, v), &intr, rig.max_depth);
        image.extend_from_slice(&view.rgb);
        image.extend(view.depth.iter().flat_map(|d| d.to_le_bytes()));
    }
    std::fs::write(out.join("panorama.bin"), &image).unwrap();
    println!("panorama digest {:016x}", fnv1a(&image));
    println!(
        "wrote {}, {} ({n_rays} rays) and {}",
        ply.display(),
        out.join("rays.f32").display(),
        out.join("panorama.bin").display()
    );
}
