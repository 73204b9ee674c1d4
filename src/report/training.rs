//! The training curve of a `pretrain` run (its `train_log.parquet` and `validation.parquet`):
//! a table for the terminal and a PNG plot (loss; train and held-out PSNR against the
//! analytic Gaussians' on the same held-out views).

use std::fmt::Write;
use std::path::Path;

use anyhow::{bail, Result};

use crate::pretrain::log::{read_steps, read_validations, StepRow, ValidationRow};

fn load(dir: &Path) -> Result<(Vec<StepRow>, Vec<ValidationRow>)> {
    let steps = dir.join("train_log.parquet");
    if !steps.exists() {
        bail!("{}: no training log (train_log.parquet); run `unitedvln pretrain` first", dir.display());
    }
    let v = dir.join("validation.parquet");
    Ok((read_steps(&steps)?, if v.exists() { read_validations(&v)? } else { Vec::new() }))
}

/// Markdown tables: the step log in about ten buckets (means within each), and every
/// validation.
pub fn training_table(dir: &Path) -> Result<String> {
    let (steps, vals) = load(dir)?;
    let mut out = String::new();
    writeln!(out, "\n## Training ({} steps, {:.0} s)\n", steps.len(), steps.last().map_or(0.0, |r| r.wall_s))?;
    writeln!(out, "| steps | loss | L1 | L2 | SSIM | PSNR (dB) | grad norm |")?;
    writeln!(out, "|---|---|---|---|---|---|---|")?;
    let bucket = steps.len().div_ceil(10).max(1);
    for chunk in steps.chunks(bucket) {
        let n = chunk.len() as f64;
        let m = |f: &dyn Fn(&StepRow) -> f64| chunk.iter().map(f).sum::<f64>() / n;
        writeln!(
            out,
            "| {}–{} | {:.4} | {:.4} | {:.5} | {:.3} | {:.2} | {:.3} |",
            chunk[0].step,
            chunk[chunk.len() - 1].step,
            m(&|r| r.loss),
            m(&|r| r.l1),
            m(&|r| r.l2),
            m(&|r| r.ssim),
            m(&|r| r.psnr),
            m(&|r| r.grad_norm)
        )?;
    }
    if !vals.is_empty() {
        writeln!(
            out,
            "\n| step | held-out views | PSNR learned | PSNR analytic | Δ PSNR | SSIM learned | SSIM analytic |"
        )?;
        writeln!(out, "|---|---|---|---|---|---|---|")?;
        for v in &vals {
            writeln!(
                out,
                "| {} | {} | {:.2} | {:.2} | {:+.2} | {:.3} | {:.3} |",
                v.step,
                v.views,
                v.psnr,
                v.analytic_psnr,
                v.psnr - v.analytic_psnr,
                v.ssim,
                v.analytic_ssim
            )?;
        }
    }
    Ok(out)
}

// A 3×5 pixel font for the axis numbers.
const DIGITS: [[u8; 5]; 13] = [
    [7, 5, 5, 5, 7], // 0
    [2, 6, 2, 2, 7], // 1
    [7, 1, 7, 4, 7], // 2
    [7, 1, 7, 1, 7], // 3
    [5, 5, 7, 1, 1], // 4
    [7, 4, 7, 1, 7], // 5
    [7, 4, 7, 5, 7], // 6
    [7, 1, 1, 1, 1], // 7
    [7, 5, 7, 5, 7], // 8
    [7, 5, 7, 1, 7], // 9
    [0, 0, 0, 0, 2], // .
    [0, 0, 7, 0, 0], // -
    [0, 0, 0, 0, 0], // space
];

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }
    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            self.set(x.round() as i64, y.round() as i64, c);
            self.set(x.round() as i64, y.round() as i64 + 1, c);
        }
    }
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let g = match ch {
                '0'..='9' => DIGITS[ch as usize - '0' as usize],
                '.' => DIGITS[10],
                '-' => DIGITS[11],
                _ => DIGITS[12],
            };
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                            self.set(x + k as i64 * 8 + col as i64 * 2 + dx, y + row as i64 * 2 + dy, c);
                        }
                    }
                }
            }
        }
    }
}

/// A panel's data range and placement.
struct Panel {
    x0: f64,
    y0: f64,
    w: f64,
    h: f64,
    steps: (f64, f64),
    values: (f64, f64),
}

impl Panel {
    fn at(&self, step: f64, v: f64) -> (f64, f64) {
        let fx = (step - self.steps.0) / (self.steps.1 - self.steps.0).max(1e-9);
        let fy = (v - self.values.0) / (self.values.1 - self.values.0).max(1e-9);
        (self.x0 + fx * self.w, self.y0 + (1.0 - fy) * self.h)
    }
    fn frame(&self, c: &mut Canvas) {
        let grey = [170, 170, 170];
        c.line((self.x0, self.y0), (self.x0, self.y0 + self.h), grey);
        c.line((self.x0, self.y0 + self.h), (self.x0 + self.w, self.y0 + self.h), grey);
        for k in 0..=4 {
            let v = self.values.0 + (self.values.1 - self.values.0) * k as f64 / 4.0;
            let (_, y) = self.at(self.steps.0, v);
            c.line((self.x0 - 4.0, y), (self.x0, y), grey);
            c.text(self.x0 as i64 - 52, y as i64 - 5, &tick_label(v), [60, 60, 60]);
        }
        for k in 0..=4 {
            let s = self.steps.0 + (self.steps.1 - self.steps.0) * k as f64 / 4.0;
            let (x, _) = self.at(s, self.values.0);
            c.line((x, self.y0 + self.h), (x, self.y0 + self.h + 4.0), grey);
            c.text(x as i64 - 8, (self.y0 + self.h) as i64 + 8, &format!("{:.0}", s), [60, 60, 60]);
        }
    }
    fn series(&self, c: &mut Canvas, pts: &[(f64, f64)], colour: [u8; 3]) {
        for w in pts.windows(2) {
            c.line(self.at(w[0].0, w[0].1), self.at(w[1].0, w[1].1), colour);
        }
        if pts.len() == 1 {
            let (x, y) = self.at(pts[0].0, pts[0].1);
            for d in -2..=2 {
                c.set(x as i64 + d, y as i64, colour);
                c.set(x as i64, y as i64 + d, colour);
            }
        }
    }
}

/// At most six characters: 123, 12.3, 1.234, 0.0123.
fn tick_label(v: f64) -> String {
    match v.abs() {
        a if a >= 100.0 => format!("{v:.0}"),
        a if a >= 10.0 => format!("{v:.1}"),
        a if a >= 1.0 => format!("{v:.2}"),
        _ => format!("{v:.4}"),
    }
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) =
        vals.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

/// Moving average over `k` steps.
fn smooth(v: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    (0..v.len())
        .map(|i| {
            let a = i.saturating_sub(k / 2);
            let b = (i + k / 2 + 1).min(v.len());
            (v[i].0, v[a..b].iter().map(|p| p.1).sum::<f64>() / (b - a) as f64)
        })
        .collect()
}

/// Writes the plot: left, the training loss (grey: every step; black: smoothed); right,
/// PSNR in dB (blue: training batches, smoothed; red: held-out views, learned Gaussians;
/// green: the same views from the analytic initialiser).
pub fn training_plot(dir: &Path, png: &Path) -> Result<()> {
    let (steps, vals) = load(dir)?;
    if steps.is_empty() {
        bail!("{}: the training log has no steps", dir.display());
    }
    let (w, h) = (960usize, 400usize);
    let mut c = Canvas { w, h, px: vec![255; w * h * 3] };
    let s_range = (steps[0].step as f64, steps[steps.len() - 1].step.max(steps[0].step + 1) as f64);
    let loss: Vec<(f64, f64)> = steps.iter().map(|r| (r.step as f64, r.loss)).collect();
    let k = (steps.len() / 20).max(1);
    let left =
        Panel { x0: 70.0, y0: 20.0, w: 360.0, h: 330.0, steps: s_range, values: range(loss.iter().map(|p| p.1)) };
    left.frame(&mut c);
    left.series(&mut c, &loss, [200, 200, 200]);
    left.series(&mut c, &smooth(&loss, k), [0, 0, 0]);
    let train_psnr: Vec<(f64, f64)> = steps.iter().map(|r| (r.step as f64, r.psnr)).collect();
    let learned: Vec<(f64, f64)> = vals.iter().map(|v| (v.step as f64, v.psnr)).collect();
    let analytic: Vec<(f64, f64)> = vals.iter().map(|v| (v.step as f64, v.analytic_psnr)).collect();
    let all = train_psnr.iter().chain(&learned).chain(&analytic).map(|p| p.1);
    let right = Panel { x0: 560.0, y0: 20.0, w: 360.0, h: 330.0, steps: s_range, values: range(all) };
    right.frame(&mut c);
    right.series(&mut c, &smooth(&train_psnr, k), [40, 90, 220]);
    right.series(&mut c, &analytic, [30, 160, 60]);
    right.series(&mut c, &learned, [220, 40, 40]);
    crate::report::write_png(png, &c.px, w as u32, h as u32)
}
