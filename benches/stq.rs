//! Search-Then-Query time per step over one 15-step episode at the default camera (224²,
//! 12 views): the incremental sampler against from-scratch `search_then_query` on
//! B_t ∩ radius (the baseline), same run, same points. Run with `make bench`; results go
//! to BENCHMARKS.md. `STQ_BENCH_REPEATS` sets the repeats (default 3; medians printed),
//! `STQ_BENCH_SCRATCH_REPEATS` those of the from-scratch baseline (default the same).

use std::time::Instant;

mod common;

use unitedvln::pipeline::PipelineConfig;
use unitedvln::stq::{search_then_query, within_radius, IncrementalStq};

const STEPS: usize = 15;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/default.toml")).unwrap();
    let mut cfg = PipelineConfig::parse(&text, "pipelines/default.toml").unwrap();
    let env = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<usize>().ok());
    let repeats = env("STQ_BENCH_REPEATS").unwrap_or(3);
    let scratch_repeats = env("STQ_BENCH_SCRATCH_REPEATS").unwrap_or(repeats);
    let rig = cfg.rig();
    let (what, steps) = common::episode(&mut cfg, STEPS);
    let steps: Vec<([f64; 3], Vec<[f32; 3]>)> = steps.into_iter().map(|s| (s.0, s.1)).collect();
    let total: usize = steps.iter().map(|s| s.1.len()).sum();
    println!(
        "{what}; {}x{} x {} views; {total} points in B_15; {} threads; {repeats} repeats ({scratch_repeats} from scratch)",
        rig.intrinsics.width,
        rig.intrinsics.height,
        rig.views,
        rayon::current_num_threads()
    );

    let params = &cfg.stq;
    let mut inc_times = vec![Vec::new(); STEPS];
    let mut kept = vec![Vec::new(); STEPS];
    for _ in 0..repeats {
        let mut inc = IncrementalStq::new(params);
        for (t, (centre, new)) in steps.iter().enumerate() {
            let start = Instant::now();
            let res = inc.step(new, *centre);
            inc_times[t].push(start.elapsed().as_secs_f64());
            kept[t] = res.keep;
        }
    }
    // From scratch is measured at steps 1, 6 and 15 (Σ_t |B_t| over every step would take
    // many minutes); its output is checked against the incremental sampler's.
    let measured = [1usize, 6, 15];
    let mut scratch_times = Vec::new();
    let mut window = Vec::new();
    let mut b: Vec<[f32; 3]> = Vec::new();
    for (t, (centre, new)) in steps.iter().enumerate() {
        b.extend_from_slice(new);
        let within: Vec<usize> = (0..b.len()).filter(|&i| within_radius(&b[i], centre, params.radius)).collect();
        window.push((b.len(), within.len()));
        if !measured.contains(&(t + 1)) {
            continue;
        }
        let pts: Vec<[f32; 3]> = within.iter().map(|&i| b[i]).collect();
        let mut times = Vec::new();
        for _ in 0..scratch_repeats {
            let start = Instant::now();
            let res = search_then_query(&pts, params);
            times.push(start.elapsed().as_secs_f64());
            let keep: Vec<usize> = res.keep.iter().map(|&k| within[k]).collect();
            assert_eq!(keep, kept[t], "step {}: incremental and from-scratch keep the same points", t + 1);
        }
        scratch_times.push((t + 1, median(times)));
    }

    let inc_med: Vec<f64> = inc_times.into_iter().map(median).collect();
    println!("step      |B_t|  |B_t ∩ radius|  incremental_s  from_scratch_s");
    for (t, m) in inc_med.iter().enumerate() {
        let (nb, nw) = window[t];
        let scratch = scratch_times.iter().find(|s| s.0 == t + 1).map_or(String::new(), |s| format!("{:.3}", s.1));
        println!("{:>4}  {nb:>9}  {nw:>14}  {m:>13.3}  {scratch:>14}", t + 1);
    }
    let s1 = scratch_times[0].1;
    let s15 = scratch_times[2].1;
    println!(
        "step 15 / step 1: incremental {:.2}x, from scratch {:.2}x; incremental episode total {:.2} s",
        inc_med[STEPS - 1] / inc_med[0],
        s15 / s1,
        inc_med.iter().sum::<f64>()
    );
}
