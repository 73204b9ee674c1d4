#![allow(dead_code)]
//! Helpers shared by the integration tests.

pub mod gsplat_case;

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
    unitedvln_env(args, &[])
}

/// Runs the binary with arguments and extra environment variables.
pub fn unitedvln_env(args: &[&str], env: &[(&str, &str)]) -> Output {
    command(args).envs(env.iter().copied()).output().expect("binary runs")
}

/// The binary with arguments and info logging, to be changed further before it runs.
pub fn command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_unitedvln"));
    c.args(args).env("RUST_LOG", "info");
    c
}

/// The GPU tests run on whatever wgpu adapter there is (lavapipe in CI). Without one (no
/// Vulkan loader or driver: a fresh machine) they skip with one line saying what to install,
/// unless UNITEDVLN_REQUIRE_GPU=1 — which .ci/run sets, after installing lavapipe — makes
/// that a failure, so CI never passes with the GPU path untested.
pub fn skip_gpu_tests() -> bool {
    use unitedvln::render::splat::gpu::{GpuOptions, GpuSplatter};
    static PROBE: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    let probe =
        PROBE.get_or_init(|| GpuSplatter::open(&GpuOptions::default(), true).map(|_| ()).map_err(|e| format!("{e:#}")));
    match probe {
        Ok(()) => false,
        Err(e) if std::env::var("UNITEDVLN_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
            panic!("UNITEDVLN_REQUIRE_GPU=1 but there is no GPU adapter: {e}")
        }
        Err(_) => {
            // Once per test binary, and past the test harness's output capture (which hides
            // what passing tests print), so the user sees why the GPU tests did not run.
            static SAID: std::sync::Once = std::sync::Once::new();
            SAID.call_once(|| {
                use std::io::Write;
                let _ = writeln!(
                    std::io::stderr(),
                    "GPU tests skipped: no Vulkan adapter (install one with `apt-get install libvulkan1 mesa-vulkan-drivers`; UNITEDVLN_REQUIRE_GPU=1 makes this a failure)"
                );
            });
            true
        }
    }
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
