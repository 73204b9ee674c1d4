//! `make bench`: the splatting renderer and STQ on the default pipeline's own data.
//!
//! Builds the first episode of `pipelines/default.toml` in memory (simulate → project →
//! STQ → analytic Gaussians), then times:
//! - STQ on B_0 (one step: 12 × 224² = 602,112 points);
//! - a 12-view 224² panorama from 20k, 100k and 500k of that episode's Gaussians, with 3
//!   and 32 channels (tiled renderer, all threads);
//! - the naive baseline in the same run: no tiles, every Gaussian splatted over its own
//!   pixel rectangle in global depth order (views in parallel).
//!
//! - the wgpu path on whatever adapter there is (lavapipe here, which measures plumbing;
//!   a real GPU elsewhere): the 100k panorama with 3 and 32 channels and a batch of 16
//!   panoramas, next to the CPU path in the same run.
//!
//! Results go to BENCHMARKS.md.

use std::time::Instant;

use rayon::prelude::*;
use unitedvln::dataset::trajectories::ViewRow;
use unitedvln::gaussians::{AnalyticInitialiser, GaussianInitialiser};
use unitedvln::pipeline::PipelineConfig;
use unitedvln::render::splat::{
    self, Gaussians, SplatCamera, SplatImage, SplatSettings, ALPHA_THRESHOLD, TRANSMITTANCE_MIN,
};
use unitedvln::sim::render_panorama;
use unitedvln::stages::project::project_view;
use unitedvln::stq::search_then_query;
use unitedvln::world::simulator::{plan_scene, scene_house};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<T>(runs: usize, mut f: impl FnMut() -> T) -> f64 {
    median(
        (0..runs)
            .map(|_| {
                let t = Instant::now();
                std::hint::black_box(f());
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// The baseline: project (same kernel), sort every Gaussian by depth once, then splat each
/// over the pixels of its radius rectangle, front to back, per-pixel transmittance.
fn naive_view(g: &Gaussians, cam: &SplatCamera, settings: &SplatSettings) -> SplatImage {
    let proj = splat::project(g, cam, settings);
    let mut order: Vec<usize> = (0..g.len()).filter(|&i| proj[i].radius[0] > 0 && proj[i].radius[1] > 0).collect();
    order.sort_by(|&a, &b| proj[a].depth.total_cmp(&proj[b].depth).then(a.cmp(&b)));
    let (w, h, ch) = (cam.width as i32, cam.height as i32, g.channels);
    let mut colour = vec![0f32; (w * h) as usize * ch];
    let mut t_acc = vec![1f32; (w * h) as usize];
    let mut done = vec![false; (w * h) as usize];
    let mut count = vec![0f32; (w * h) as usize];
    for i in order {
        let p = &proj[i];
        let (x0, x1) = (
            (p.mean2d[0] - p.radius[0] as f32).floor().max(0.0) as i32,
            ((p.mean2d[0] + p.radius[0] as f32).ceil() as i32).min(w),
        );
        let (y0, y1) = (
            (p.mean2d[1] - p.radius[1] as f32).floor().max(0.0) as i32,
            ((p.mean2d[1] + p.radius[1] as f32).ceil() as i32).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let k = (y * w + x) as usize;
                if done[k] {
                    continue;
                }
                let (dx, dy) = (p.mean2d[0] - (x as f32 + 0.5), p.mean2d[1] - (y as f32 + 0.5));
                let c = p.conic;
                let sigma = 0.5 * (c[0] * dx * dx + c[2] * dy * dy) + c[1] * dx * dy;
                let a = settings.alpha_max.min(g.opacities[i] * (-sigma).exp());
                if sigma < 0.0 || a < ALPHA_THRESHOLD {
                    continue;
                }
                let next = t_acc[k] * (1.0 - a);
                if next <= TRANSMITTANCE_MIN {
                    done[k] = true;
                    continue;
                }
                let vis = a * t_acc[k];
                for q in 0..ch {
                    colour[k * ch + q] += g.features[i * ch + q] * vis;
                }
                t_acc[k] = next;
                count[k] += 1.0;
            }
        }
    }
    let alpha = t_acc.iter().map(|t| 1.0 - t).collect();
    // `depth` carries the number of Gaussians composited per pixel (a work count).
    SplatImage { width: cam.width, height: cam.height, channels: ch, colour, alpha, depth: count }
}

fn subsample(g: &Gaussians, n: usize, channels: usize) -> Gaussians {
    let stride = g.len() as f64 / n as f64;
    let idx: Vec<usize> = (0..n).map(|k| (k as f64 * stride) as usize).collect();
    let features = idx
        .iter()
        .flat_map(|&i| {
            (0..channels)
                .map(move |c| if c < 3 { g.features[i * 3 + c] } else { ((i * 31 + c * 17) % 97) as f32 / 97.0 })
        })
        .collect();
    Gaussians {
        means: idx.iter().map(|&i| g.means[i]).collect(),
        quats: idx.iter().map(|&i| g.quats[i]).collect(),
        scales: idx.iter().map(|&i| g.scales[i]).collect(),
        opacities: idx.iter().map(|&i| g.opacities[i]).collect(),
        features,
        channels,
    }
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let rig = cfg.rig();
    let house = scene_house(&cfg, 0);
    // The longest episode of the first house, so the last step has enough Gaussians for 500k.
    let ep =
        plan_scene(&cfg, 0, &house).unwrap().into_iter().max_by_key(|e| e.episode.waypoints.len()).unwrap().episode;
    println!("threads: {}; episode {} steps", rayon::current_num_threads(), ep.waypoints.len());

    // B_t of the episode, step by step.
    let mut xyz: Vec<[f32; 3]> = Vec::new();
    let mut rgb: Vec<[u8; 3]> = Vec::new();
    let mut b0 = 0;
    for (t, (&pos, &heading)) in ep.waypoints.iter().zip(&ep.headings).enumerate() {
        let views = render_panorama(&house.scene, &rig, pos, heading);
        for (v, view) in views.into_iter().enumerate() {
            let row = ViewRow {
                episode_id: String::new(),
                step: t as u32,
                view: v as u32,
                pose: rig.pose(pos, heading, v as u32),
                intrinsics: rig.intrinsics,
                rgb: view.rgb,
                depth: view.depth,
            };
            let (p, _) = project_view(&row, cfg.camera.max_depth);
            xyz.extend(p.xyz);
            rgb.extend(p.rgb);
        }
        if t == 0 {
            b0 = xyz.len();
        }
    }
    let stq_s = time(3, || search_then_query(&xyz[..b0], &cfg.stq));
    let res0 = search_then_query(&xyz[..b0], &cfg.stq);
    println!("STQ on B_0 ({b0} points → {} primitives): median {stq_s:.3} s over 3 runs", res0.keep.len());
    let t = Instant::now();
    let res = search_then_query(&xyz, &cfg.stq);
    println!(
        "STQ on B_{} ({} points → {} primitives): {:.3} s (one run)",
        ep.waypoints.len() - 1,
        xyz.len(),
        res.keep.len(),
        t.elapsed().as_secs_f64()
    );

    let pts: Vec<[f32; 3]> = res.keep.iter().map(|&i| xyz[i]).collect();
    let cols: Vec<[u8; 3]> = res.keep.iter().map(|&i| rgb[i]).collect();
    let init = AnalyticInitialiser::default().initialise(&pts, &cols);
    let all = Gaussians {
        means: pts.clone(),
        quats: init.quats,
        scales: init.scales,
        opacities: init.opacities,
        features: cols.iter().flat_map(|c| c.map(|v| v as f32 / 255.0)).collect(),
        channels: 3,
    };
    let last = ep.waypoints.len() - 1;
    let cams: Vec<SplatCamera> = (0..rig.views)
        .map(|v| SplatCamera::from_pose(&rig.pose(ep.waypoints[last], ep.headings[last], v), &rig.intrinsics))
        .collect();
    let settings = SplatSettings::default();
    {
        // Where the time goes, 100k Gaussians, 3 channels, one thread per view.
        let g = subsample(&all, 100_000.min(all.len()), 3);
        let (mut tp, mut tb, mut ts, mut tr, mut pairs) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for cam in &cams {
            let t = Instant::now();
            let proj = splat::project(&g, cam, &settings);
            tp += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let mut isects = splat::bin_tiles(&proj, cam);
            tb += t.elapsed().as_secs_f64();
            let t = Instant::now();
            splat::sort_intersections(&mut isects);
            let (tw, th) = cam.tiles();
            let ranges = splat::tile_ranges(&isects, tw * th);
            ts += t.elapsed().as_secs_f64();
            let t = Instant::now();
            std::hint::black_box(splat::rasterize(&g, &proj, &isects, &ranges, cam, &settings));
            tr += t.elapsed().as_secs_f64();
            pairs += isects.len();
        }
        // How much work a panorama is: pixel evaluations inside contribution rectangles.
        let mut evals = 0u64;
        for cam in &cams {
            let proj = splat::project(&g, cam, &settings);
            for (i, p) in proj.iter().enumerate() {
                if p.radius[0] > 0 {
                    let r = splat::contribution_rect(p, g.opacities[i]);
                    let w = (r[2].min(cam.width as i64) - r[0].max(0)).max(0) as u64;
                    let h = (r[3].min(cam.height as i64) - r[1].max(0)).max(0) as u64;
                    evals += w * h;
                }
            }
        }
        // Composites actually done (the naive splatter's count equals the tiled one's).
        let mut composites = 0u64;
        for cam in &cams {
            let img = naive_view(&g, cam, &settings);
            composites += img.depth.iter().map(|&d| d as u64).sum::<u64>();
        }
        println!("composited (pixel, Gaussian) pairs: {:.1} M per panorama", composites as f64 / 1e6);
        println!("pixel evaluations in contribution rectangles: {:.1} M per panorama", evals as f64 / 1e6);
        println!("\nbreakdown, 100k Gaussians x 12 views, 3 channels: project {tp:.3} s, bin {tb:.3} s, sort+ranges {ts:.3} s, rasterize {tr:.3} s; {pairs} tile pairs");
    }
    println!("\n| Gaussians | channels | tiled panorama (median of 5) | naive baseline (median of 3) | ratio |");
    println!("|---|---|---|---|---|");
    for &n in &[20_000usize, 100_000, 500_000] {
        if n > all.len() {
            println!("| {n} | - | only {} Gaussians in this episode | | |", all.len());
            continue;
        }
        for &ch in &[3usize, 32] {
            let g = subsample(&all, n, ch);
            let tiled = time(5, || splat::render_views(&g, &cams, &settings));
            let naive = if n <= 100_000 {
                Some(time(3, || cams.par_iter().map(|c| naive_view(&g, c, &settings)).collect::<Vec<_>>()))
            } else {
                None
            };
            match naive {
                Some(b) => println!("| {n} | {ch} | {tiled:.3} s | {b:.3} s | {:.1}x |", b / tiled),
                None => println!("| {n} | {ch} | {tiled:.3} s | (not run above 100k) | |"),
            }
        }
    }

    gpu_section(&all, &cams, &ep, &rig, &settings);
}

fn gpu_section(
    all: &Gaussians,
    cams: &[SplatCamera],
    ep: &unitedvln::sim::Episode,
    rig: &unitedvln::sim::Rig,
    settings: &SplatSettings,
) {
    use unitedvln::render::splat::gpu::{GpuOptions, GpuSplatter};
    let gpu = match GpuSplatter::open(&GpuOptions::default(), true) {
        Ok(g) => g,
        Err(e) => {
            println!("\nGPU path: not run ({e:#})");
            return;
        }
    };
    let a = gpu.adapter();
    println!(
        "\nGPU adapter: {} ({:?}, {} backend, driver {} {}); largest binding {} MiB",
        a.name,
        a.device_type,
        a.backend,
        a.driver,
        a.driver_info,
        gpu.max_binding_bytes() >> 20
    );
    let runs: usize = std::env::var("UNITEDVLN_BENCH_GPU_RUNS").ok().and_then(|v| v.parse().ok()).unwrap_or(5);
    let n = 100_000.min(all.len());
    println!(
        "\n| case ({n} Gaussians, 224², 12 views) | GPU median of {runs} | panoramas/s | CPU median of 3 | CPU / GPU |"
    );
    println!("|---|---|---|---|---|");
    for &ch in &[3usize, 32] {
        let g = subsample(all, n, ch);
        gpu.render(&[(&g, cams)], settings).unwrap(); // builds the pipeline, sizes the buffers
        let t_gpu = time(runs, || gpu.render(&[(&g, cams)], settings).unwrap());
        let t_cpu = time(3, || splat::render_views(&g, cams, settings));
        println!(
            "| 1 panorama, {ch} channels | {t_gpu:.4} s | {:.1} | {t_cpu:.3} s | {:.2}x |",
            1.0 / t_gpu,
            t_cpu / t_gpu
        );
    }
    // 16 panoramas at 16 poses along the episode (each its own scene in the batch).
    let g = subsample(all, n, 3);
    let poses: Vec<Vec<SplatCamera>> = (0..16)
        .map(|k| {
            let t = k % ep.waypoints.len();
            let heading = ep.headings[t] + 0.1 * k as f64;
            (0..rig.views)
                .map(|v| SplatCamera::from_pose(&rig.pose(ep.waypoints[t], heading, v), &rig.intrinsics))
                .collect()
        })
        .collect();
    let batch: Vec<(&Gaussians, &[SplatCamera])> = poses.iter().map(|c| (&g, &c[..])).collect();
    gpu.render(&batch, settings).unwrap();
    let t_gpu = time(runs, || gpu.render(&batch, settings).unwrap());
    let t_cpu = time(3, || batch.iter().map(|(g, c)| splat::render_views(g, c, settings)).collect::<Vec<_>>());
    println!(
        "| batch of 16 panoramas, 3 channels ({} sub-batches) | {t_gpu:.4} s | {:.1} | {t_cpu:.3} s | {:.2}x |",
        gpu.last_batch_pieces(),
        16.0 / t_gpu,
        t_cpu / t_gpu
    );
}
