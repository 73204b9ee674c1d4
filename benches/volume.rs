//! Volume rendering of the feature cloud (Eq. 8–11): one 12-view panorama at 14×14 rays,
//! search-then-query against dense (every one of the 256 samples, K-NN at each), same
//! cloud, rays, weights and run; and HNR's variant (8×8 rays, K = 4, 8 samples per ray).
//!
//! The cloud is M_t of the default pipeline's benchmark episode (the one `benches/stq.rs`
//! uses) at t = 6 and t = 15: every 14×14 patch of every view with a valid depth, placed as
//! the encode stage places it, with seeded random 768-d features (the renderer's cost does
//! not depend on their values). The panorama is rendered at the agent's position and
//! heading of step t. Weights: `random:0` at the default sizes. Run with `make bench` or
//! `cargo bench --bench volume`; `VOLUME_BENCH_REPEATS` (default 5) and
//! `VOLUME_BENCH_DENSE_REPEATS` (default 3) set the repeats; medians are printed.

use std::time::Instant;

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use unitedvln::dataset::feature_cloud::FeatureCloud;
use unitedvln::dataset::trajectories::ViewRow;
use unitedvln::encoder::ClipConfig;
use unitedvln::geometry::{Intrinsics, Pose};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::render::volume::sampling::sample_rays;
use unitedvln::render::volume::{CloudIndex, RayGrid, Sampling, VolumeRenderer, VolumeSettings};
use unitedvln::sim::render_panorama;
use unitedvln::stages::encode::patch_points;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Timing {
    sampling: f64,
    network: f64,
    total: f64,
    samples: usize,
    neighbours: usize,
    embeddings: Vec<f32>,
    opacity: Vec<f32>,
}

/// Times `repeats` renders: sampling (search and query), the networks (φ1–φ3, compositing
/// and φf), and the whole.
fn time(renderer: &VolumeRenderer, cloud: &FeatureCloud, cameras: &[(Pose, Intrinsics)], repeats: usize) -> Timing {
    let (mut s, mut n, mut t) = (Vec::new(), Vec::new(), Vec::new());
    let mut last = None;
    for _ in 0..repeats {
        let start = Instant::now();
        let rays = RayGrid::new(cameras, renderer.settings.rays);
        let index = CloudIndex::new(cloud);
        let samples = sample_rays(&index, &rays, &renderer.settings);
        let sampled = Instant::now();
        let out = renderer.net.render_rays(cloud, &samples, &rays).unwrap();
        let emb = renderer.net.embed_views(&out.features).unwrap();
        let embeddings: Vec<f32> = emb.flatten_all().unwrap().to_vec1().unwrap();
        let end = Instant::now();
        s.push((sampled - start).as_secs_f64());
        n.push((end - sampled).as_secs_f64());
        t.push((end - start).as_secs_f64());
        let opacity: Vec<f32> = out.opacity.flatten_all().unwrap().to_vec1().unwrap();
        last = Some((samples.len(), samples.point.len(), embeddings, opacity));
    }
    let (samples, neighbours, embeddings, opacity) = last.expect("at least one repeat");
    Timing { sampling: median(s), network: median(n), total: median(t), samples, neighbours, embeddings, opacity }
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let mut cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<usize>().ok());
    let repeats = env("VOLUME_BENCH_REPEATS").unwrap_or(5).max(1);
    let dense_repeats = env("VOLUME_BENCH_DENSE_REPEATS").unwrap_or(3).max(1);
    let rig = cfg.rig();
    let (what, house, poses) = common::episode_poses(&mut cfg, 15);
    let clip = ClipConfig::default();
    let width = clip.hidden;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    // M_t per step.
    let mut clouds = Vec::new();
    let mut cloud = FeatureCloud { width, ..FeatureCloud::default() };
    for (t, &(p, h)) in poses.iter().enumerate() {
        for (v, view) in render_panorama(&house.scene, &rig, p, h).into_iter().enumerate() {
            let row = ViewRow {
                episode_id: String::new(),
                step: t as u32,
                view: v as u32,
                pose: rig.pose(p, h, v as u32),
                intrinsics: rig.intrinsics,
                rgb: view.rgb,
                depth: view.depth,
            };
            for pt in patch_points(&row, &clip, rig.max_depth) {
                let f: Vec<f32> = (0..width).map(|_| rng.random_range(-1.0..1.0)).collect();
                let xyz = [pt.xyz[0] as f32, pt.xyz[1] as f32, pt.xyz[2] as f32];
                cloud.push(xyz, pt.theta as f32, pt.scale as f32, &f);
            }
        }
        clouds.push(cloud.clone());
    }
    println!(
        "{what}; {} threads; {repeats} repeats ({dense_repeats} dense); weights random:0, default sizes",
        rayon::current_num_threads()
    );
    let stq = VolumeSettings::default();
    let dense = VolumeSettings { sampling: Sampling::Dense, ..stq.clone() };
    let hnr = VolumeSettings::hnr();
    let stq_r = VolumeRenderer::new(&stq).unwrap();
    let dense_r = VolumeRenderer::new(&dense).unwrap();
    let hnr_r = VolumeRenderer::new(&hnr).unwrap();
    println!(
        "{:>4} {:>7} {:<18} {:>9} {:>10} {:>10} {:>10} {:>10}",
        "t", "|M_t|", "renderer", "samples", "neighbours", "sampling_s", "network_s", "total_s"
    );
    for t in [6usize, 15] {
        let m = &clouds[t - 1];
        let (p, h) = poses[t - 1];
        let cameras: Vec<(Pose, Intrinsics)> = (0..rig.views).map(|v| (rig.pose(p, h, v), rig.intrinsics)).collect();
        let a = time(&stq_r, m, &cameras, repeats);
        let b = time(&dense_r, m, &cameras, dense_repeats);
        let c = time(&hnr_r, m, &cameras, repeats);
        for (name, x) in [("search-then-query", &a), ("dense", &b), ("hnr (8x8, K=4, 8)", &c)] {
            println!(
                "{t:>4} {:>7} {name:<18} {:>9} {:>10} {:>10.3} {:>10.3} {:>10.3}",
                m.len(),
                x.samples,
                x.neighbours,
                x.sampling,
                x.network,
                x.total
            );
        }
        let diff = a.embeddings.iter().zip(&b.embeddings).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        let covered = a.opacity.iter().filter(|&&o| o > 0.0).count();
        println!(
            "step {t}: dense / search-then-query {:.1}x (sampling {:.1}x, network {:.1}x); \
             panorama {:.3} s; max |Δ f_n| vs dense {diff:.2e}; rays with opacity > 0: {covered} of {}",
            b.total / a.total,
            b.sampling / a.sampling,
            b.network / a.network,
            a.total,
            a.opacity.len()
        );
    }
}
