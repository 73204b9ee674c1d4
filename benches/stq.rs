//! Search-Then-Query time per step over one 15-step episode at the default camera (224²,
//! 12 views): the incremental sampler against from-scratch `search_then_query` on
//! B_t ∩ radius (the baseline), same run, same points. Run with `make bench`; results go
//! to BENCHMARKS.md. `STQ_BENCH_REPEATS` sets the repeats (default 3; medians printed),
//! `STQ_BENCH_SCRATCH_REPEATS` those of the from-scratch baseline (default the same).
//! `STQ_BENCH_INTERLEAVED=N` also times step 1 and step 15 alternately, N pairs (wall clock,
//! and the process's CPU time, which the VM's other guests do not inflate).
//! For profiling one step alone: `STQ_PERF_CTL=FIFO` (a `perf record --control fifo:FIFO -D -1`
//! control fifo) runs steps 1 to `STQ_PERF_STEP`−1 (default 15), then `STQ_PERF_N` (default 4)
//! copies of step `STQ_PERF_STEP`, sampling enabled around each alone, and exits.

use std::time::Instant;

mod common;

use unitedvln::pipeline::PipelineConfig;
use unitedvln::stq::{search_then_query, within_radius, IncrementalStq, StqParams};

const STEPS: usize = 15;

/// CPU seconds (user + system, all threads) this process has used: unlike the wall clock, not
/// counting time the VM's cores spent on other guests or waiting.
fn cpu_seconds() -> f64 {
    // SAFETY: getrusage fills the struct it is given and reads nothing else.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    assert_eq!(rc, 0, "getrusage");
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    seconds(usage.ru_utime) + seconds(usage.ru_stime)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The sampler after `steps`: the state a timed copy of the next step starts from.
fn state_after(params: &StqParams, steps: &[([f64; 3], Vec<[f32; 3]>)]) -> IncrementalStq {
    let mut inc = IncrementalStq::new(params);
    for (centre, new) in steps {
        inc.step(new, *centre);
    }
    inc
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
    if let Ok(ctl) = std::env::var("STQ_PERF_CTL") {
        use std::io::Write;
        let which = env("STQ_PERF_STEP").unwrap_or(STEPS);
        assert!((1..=STEPS).contains(&which), "STQ_PERF_STEP must be 1 to {STEPS}");
        let n = env("STQ_PERF_N").unwrap_or(4);
        let before = state_after(params, &steps[..which - 1]);
        let mut f =
            std::fs::OpenOptions::new().write(true).open(&ctl).unwrap_or_else(|e| panic!("STQ_PERF_CTL {ctl}: {e}"));
        for _ in 0..n {
            let mut inc = before.clone();
            f.write_all(b"enable\n").unwrap();
            f.flush().unwrap();
            let start = Instant::now();
            inc.step(&steps[which - 1].1, steps[which - 1].0);
            let t = start.elapsed().as_secs_f64();
            f.write_all(b"disable\n").unwrap();
            f.flush().unwrap();
            println!("perf step {which}: {t:.3} s");
        }
        return;
    }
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
    // Step 1 and step 15 timed alternately (step 15 on copies of the state after step 14), so
    // both see the same load on a shared machine: the ratio the target is about.
    let interleaved = env("STQ_BENCH_INTERLEAVED").unwrap_or(0);
    if interleaved > 0 {
        let before_last = state_after(params, &steps[..STEPS - 1]);
        let (mut first, mut last) = (Vec::new(), Vec::new());
        let (mut first_cpu, mut last_cpu) = (Vec::new(), Vec::new());
        for _ in 0..interleaved {
            let mut inc = IncrementalStq::new(params);
            let (start, cpu) = (Instant::now(), cpu_seconds());
            inc.step(&steps[0].1, steps[0].0);
            first.push(start.elapsed().as_secs_f64());
            first_cpu.push(cpu_seconds() - cpu);
            drop(inc);
            let mut inc = before_last.clone();
            let (start, cpu) = (Instant::now(), cpu_seconds());
            inc.step(&steps[STEPS - 1].1, steps[STEPS - 1].0);
            last.push(start.elapsed().as_secs_f64());
            last_cpu.push(cpu_seconds() - cpu);
        }
        let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let (fm, lm) = (min(&first), min(&last));
        // Each pair's own ratio: its two steps ran seconds apart, so a slow phase of the
        // machine that lasts longer than a pair slows both and cancels out of it.
        let ratios: Vec<f64> = first.iter().zip(&last).map(|(f, l)| l / f).collect();
        let listed: Vec<String> = ratios.iter().map(|r| format!("{r:.2}")).collect();
        let (f, l) = (median(first), median(last));
        println!(
            "interleaved, {interleaved} pairs: medians step 1 {f:.3} s, step 15 {l:.3} s, {:.2}x; minima {fm:.3} s, {lm:.3} s, {:.2}x; pair ratios {} (median {:.2}x)",
            l / f,
            lm / fm,
            listed.join(" "),
            median(ratios)
        );
        let cpu_ratios: Vec<f64> = first_cpu.iter().zip(&last_cpu).map(|(f, l)| l / f).collect();
        let (f, l) = (median(first_cpu), median(last_cpu));
        println!(
            "interleaved CPU (user + system, both threads): medians step 1 {f:.3} s, step 15 {l:.3} s, {:.2}x; pair median {:.2}x",
            l / f,
            median(cpu_ratios)
        );
    }
    // From scratch is measured at steps 1, 6 and 15 (Σ_t |B_t| over every step would take
    // many minutes); its output is checked against the incremental sampler's.
    // STQ_BENCH_SCRATCH_REPEATS=0 skips it (for profiling the incremental sampler).
    let measured: &[usize] = if scratch_repeats == 0 { &[] } else { &[1, 6, 15] };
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
    let scratch_ratio = match scratch_times.as_slice() {
        [first, .., last] => format!("{:.2}x", last.1 / first.1),
        _ => "not measured".to_string(),
    };
    println!(
        "step 15 / step 1: incremental {:.2}x, from scratch {scratch_ratio}; incremental episode total {:.2} s",
        inc_med[STEPS - 1] / inc_med[0],
        inc_med.iter().sum::<f64>()
    );
}
