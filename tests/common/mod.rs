#![allow(dead_code)]
//! Helpers shared by the integration tests.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub const TINY: &str = include_str!("../../data_samples/tiny.toml");

/// Writes `toml` as a pipeline file in `dir` and returns its path.
pub fn write_pipeline(dir: &Path, name: &str, toml: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, toml).unwrap();
    p
}

/// Runs the binary with arguments; returns its output.
pub fn unitedvln(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_unitedvln")).args(args).env("RUST_LOG", "info").output().expect("binary runs")
}

pub fn ok(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "command failed: {stderr}");
    stderr
}

/// Every file under `root` with its bytes, sorted by path (relative).
pub fn snapshot(root: &Path) -> Vec<(String, Vec<u8>, std::time::SystemTime)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(root).unwrap().display().to_string();
                let mtime = std::fs::metadata(&p).unwrap().modified().unwrap();
                out.push((rel, std::fs::read(&p).unwrap(), mtime));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}
