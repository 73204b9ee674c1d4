//! The splatter's backward pass against its forward, on the default pipeline's own
//! Gaussians: `cargo bench --bench splat_backward` (part of `make bench`).
//!
//! Builds a 6-step episode of `pipelines/default.toml` (simulate → project → STQ →
//! analytic Gaussians), takes 100k of its Gaussians, and times, for each of the 12 224²
//! views of the last step's panorama, with 3 and 32 channels:
//! - the forward that keeps the backward's state (`render_view_recorded`);
//! - the backward of L = Σ w·(colour, alpha, depth) for fixed random w (`render_view_bwd`);
//!
//! medians of `SPLAT_BWD_REPEATS` (default 5) per view, summed over the views, all threads.
//! The target: backward no slower than 2× the forward. Results go to BENCHMARKS.md.

use std::time::Instant;

mod common;

use rand::{Rng, SeedableRng};
use unitedvln::gaussians::{AnalyticInitialiser, GaussianInitialiser};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::render::splat::backward::{render_view_bwd, render_view_recorded, ImageGrads};
use unitedvln::render::splat::{Gaussians, SplatCamera, SplatSettings};
use unitedvln::stq::search_then_query;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let mut cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let repeats: usize = std::env::var("SPLAT_BWD_REPEATS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let rig = cfg.rig();
    let (what, steps) = common::episode(&mut cfg, 6);
    let xyz: Vec<[f32; 3]> = steps.iter().flat_map(|s| s.1.iter().copied()).collect();
    let rgb: Vec<[u8; 3]> = steps.iter().flat_map(|s| s.2.iter().copied()).collect();
    let keep = search_then_query(&xyz, &cfg.stq).keep;
    let n = 100_000.min(keep.len());
    let stride = keep.len() as f64 / n as f64;
    let idx: Vec<usize> = (0..n).map(|k| keep[(k as f64 * stride) as usize]).collect();
    let pts: Vec<[f32; 3]> = idx.iter().map(|&i| xyz[i]).collect();
    let cols: Vec<[u8; 3]> = idx.iter().map(|&i| rgb[i]).collect();
    let init = AnalyticInitialiser::default().initialise(&pts, &cols);
    let centre = steps.last().unwrap().0;
    let agent = [centre[0], centre[1] - rig.camera_height, centre[2]];
    let cams: Vec<SplatCamera> =
        (0..rig.views).map(|v| SplatCamera::from_pose(&rig.pose(agent, 0.0, v), &rig.intrinsics)).collect();
    println!(
        "{what}; {} STQ primitives, {n} Gaussians used; {} views of {}x{}; {} threads; median of {repeats}",
        keep.len(),
        cams.len(),
        rig.intrinsics.width,
        rig.intrinsics.height,
        rayon::current_num_threads()
    );
    let settings = SplatSettings::default();
    println!("\n| channels | forward (12 views) | backward (12 views) | backward / forward | tile pairs |");
    println!("|---|---|---|---|---|");
    for ch in [3usize, 32] {
        let features = cols
            .iter()
            .enumerate()
            .flat_map(|(i, c)| {
                (0..ch).map(move |k| if k < 3 { c[k] as f32 / 255.0 } else { ((i * 31 + k * 17) % 97) as f32 / 97.0 })
            })
            .collect();
        let g = Gaussians {
            means: pts.clone(),
            quats: init.quats.clone(),
            scales: init.scales.clone(),
            opacities: init.opacities.clone(),
            features,
            channels: ch,
        };
        let (mut fwd, mut bwd, mut pairs) = (0.0, 0.0, 0usize);
        for (v, cam) in cams.iter().enumerate() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(v as u64);
            let px = (cam.width * cam.height) as usize;
            let w = ImageGrads {
                colour: (0..px * ch).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                alpha: (0..px).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                depth: (0..px).map(|_| rng.random_range(-0.1f32..0.1)).collect(),
            };
            let (mut tf, mut tb) = (Vec::new(), Vec::new());
            for _ in 0..repeats {
                let t = Instant::now();
                let (img, state) = render_view_recorded(&g, cam, &settings);
                tf.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                std::hint::black_box(render_view_bwd(&g, cam, &settings, &state, &img, &w));
                tb.push(t.elapsed().as_secs_f64());
                pairs = pairs.max(state.pairs.len());
            }
            fwd += median(tf);
            bwd += median(tb);
        }
        println!("| {ch} | {fwd:.3} s | {bwd:.3} s | {:.2}x | up to {pairs} per view |", bwd / fwd);
    }
}
