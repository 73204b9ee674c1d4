//! Progress on long work: a bar on a terminal; periodic log lines elsewhere (CI, Slurm),
//! where a bar would fill the log with carriage returns.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress {
    label: String,
    unit: String,
    total: u64,
    done: u64,
    bar: Option<ProgressBar>,
    last_log: Instant,
    started: Instant,
}

const LOG_EVERY: Duration = Duration::from_secs(10);

impl Progress {
    pub fn new(label: impl Into<String>, total: u64, unit: &str) -> Self {
        let label = label.into();
        let bar = std::io::stderr().is_terminal().then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template(&format!(
                    "{{prefix:>24}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{elapsed}} (eta {{eta}})"
                ))
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_prefix(label.clone());
            b
        });
        let now = Instant::now();
        Progress { label, unit: unit.to_string(), total, done: 0, bar, last_log: now, started: now }
    }

    pub fn inc(&mut self, n: u64) {
        self.done += n;
        match &self.bar {
            Some(b) => b.inc(n),
            None => {
                if self.last_log.elapsed() >= LOG_EVERY {
                    self.last_log = Instant::now();
                    tracing::info!("{}", self.line());
                }
            }
        }
    }

    /// "stq 0/2: 4/12 steps (33%), 21 s, about 42 s left".
    fn line(&self) -> String {
        let elapsed = self.started.elapsed().as_secs_f64();
        let done = self.done.min(self.total);
        let mut s = format!("{}: {}/{} {}", self.label, self.done, self.total, self.unit);
        if self.total > 0 {
            s.push_str(&format!(" ({:.0}%)", 100.0 * done as f64 / self.total as f64));
        }
        s.push_str(&format!(", {elapsed:.0} s"));
        if done > 0 && done < self.total {
            let left = elapsed * (self.total - done) as f64 / done as f64;
            s.push_str(&format!(", about {left:.0} s left"));
        }
        s
    }

    pub fn finish(self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
