//! CLIP ViT-B/16 vision tower on candle: 12 views at 224² with random weights (timing
//! only), with 1 and 2 rayon threads, as one forward and in slices, for the fused forward
//! (what the pipeline runs) and candle-transformers' reference forward. `tools/clip_bench.py` times PyTorch on the same
//! model and batch; run both in one session and record them together in BENCHMARKS.md.

use std::time::Instant;

use unitedvln::encoder::{ClipConfig, ClipVision, Forward, Weights};

fn main() {
    let cfg = ClipConfig::default();
    let n = 12;
    let pixels: Vec<f32> = (0..n * 3 * 224 * 224).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect();
    // slice 0: the whole batch in one forward (candle's own threading); otherwise slices
    // of that many images encoded side by side (what ClipVision::forward does).
    let runs = [(Forward::Reference, 3usize), (Forward::Fused, 0), (Forward::Fused, 3)];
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
                "candle ViT-B/16, {forward:?} forward, {n} views, {how}, {threads} thread(s): median {m:.3} s = {:.2} images/s",
                n as f64 / m
            );
        }
    }
}
