//! CLIP ViT-B/16 vision tower on candle: 12 views at 224² with random weights (timing
//! only), with 1 and 2 rayon threads, as one forward and in slices, for the fused forward
//! (what the pipeline runs) and candle-transformers' reference forward; then the GPU tower
//! on the wgpu adapter there is (any, lavapipe included), at `CLIP_BENCH_GPU_BATCH` images
//! (default 64 on a hardware GPU; on a software one, which takes minutes per image, 1 image
//! timed once, the first run's shader compilation included). `CLIP_BENCH_ONLY_GPU=1` skips
//! the CPU runs. `tools/clip_bench.py` times PyTorch on the same
//! model and batch; run both in one session and record them together in BENCHMARKS.md.

use std::time::Instant;

use unitedvln::encoder::{ClipConfig, ClipVision, Forward, Weights};
use unitedvln::gpu::DeviceChoice;

fn main() {
    let cfg = ClipConfig::default();
    let n = 12;
    let pixels: Vec<f32> = (0..n * 3 * 224 * 224).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    // slice 0: the whole batch in one forward (candle's own threading); otherwise slices
    // of that many images encoded side by side (what ClipVision::forward does).
    let mut runs = vec![(Forward::Reference, 3usize), (Forward::Fused, 0), (Forward::Fused, 3)];
    if std::env::var("CLIP_BENCH_ONLY_GPU").is_ok_and(|v| v == "1") {
        runs.clear();
    }
    for (forward, slice) in runs {
        let enc = ClipVision::load_with(&Weights::Random(0), &cfg, forward).unwrap();
        let batch = enc.batch(pixels.clone(), n).unwrap();
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            // candle's CPU matmul sizes its parallelism from RAYON_NUM_THREADS.
            std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
            let mut times = Vec::new();
            for _ in 0..3 {
                let t = Instant::now();
                pool.install(|| std::hint::black_box(enc.forward_sliced(&batch, slice).unwrap()));
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let m = times[1];
            let how = if slice == 0 { "one forward".to_string() } else { format!("slices of {slice}") };
            println!(
                "candle ViT-B/16, {} forward, {n} views, {how}, {threads} thread(s): median {m:.3} s = {:.2} images/s",
                forward.name(),
                n as f64 / m
            );
        }
    }
    gpu(&cfg);
}

fn gpu(cfg: &ClipConfig) {
    let enc = match ClipVision::load_on(&Weights::Random(0), cfg, DeviceChoice::Gpu) {
        Ok(e) => e,
        Err(e) => {
            println!("GPU CLIP: skipped ({e:#})");
            return;
        }
    };
    let adapter = enc.describe_device();
    let software = adapter["device_type"] == "CPU (software)";
    let n: usize = std::env::var("CLIP_BENCH_GPU_BATCH").ok().and_then(|v| v.parse().ok()).unwrap_or(if software {
        12
    } else {
        64
    });
    let pixels: Vec<f32> = (0..n * 3 * 224 * 224).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    let batch = enc.batch(pixels, n).unwrap();
    // On hardware the first forward pays for shader compilation and buffer creation and is
    // not timed; then the median of 3.
    if !software {
        std::hint::black_box(enc.forward(&batch).unwrap());
    }
    let mut times = Vec::new();
    for _ in 0..if software { 1 } else { 3 } {
        let t = Instant::now();
        std::hint::black_box(enc.forward(&batch).unwrap());
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(|a, b| a.total_cmp(b));
    let m = times[times.len() / 2];
    println!(
        "GPU CLIP ViT-B/16 on {} ({}, {}), {n} views: median {m:.3} s = {:.1} images/s (host to host: upload, forward, readback)",
        adapter["adapter"].as_str().unwrap_or("?"),
        adapter["device_type"].as_str().unwrap_or("?"),
        adapter["driver"].as_str().unwrap_or("?"),
        n as f64 / m
    );
}
