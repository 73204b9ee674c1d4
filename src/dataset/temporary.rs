//! Temporary files of atomic writes: their names, the ones in flight, and the stale ones
//! that killed runs leave behind.
//!
//! A file is written as `.NAME.<host>.<pid>.tmp` beside its target and renamed into place.
//! The name says who owns it, so a later run can tell a stale temporary (its process is no
//! longer running on this host) from one that another array task sharing the root is still
//! writing. The temporaries in flight are registered here so that SIGTERM and SIGINT — what
//! Slurm sends at a time limit or preemption, and Ctrl-C — remove them before the process
//! exits.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, SystemTime};

/// Temporaries written by this process and not yet renamed or removed.
static IN_FLIGHT: Mutex<BTreeSet<PathBuf>> = Mutex::new(BTreeSet::new());

/// A temporary of another host is taken as stale when it has not been written for this long
/// (we cannot ask that host whether its owner still runs).
pub const FOREIGN_STALE_AFTER: Duration = Duration::from_secs(6 * 3600);

/// This machine's host name, as it appears in temporary names (no separators).
pub fn host() -> &'static str {
    static HOST: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    HOST.get_or_init(|| {
        let mut buf = [0u8; 256];
        // SAFETY: the buffer is valid for its length; gethostname writes a NUL-terminated name.
        let rc = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) };
        let name = if rc == 0 {
            let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
            String::from_utf8_lossy(&buf[..end]).to_string()
        } else {
            String::new()
        };
        let clean: String =
            name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).collect();
        if clean.is_empty() {
            "localhost".to_string()
        } else {
            clean
        }
    })
}

/// `.NAME.<host>.<pid>.tmp` beside the target: the leading dot keeps pyarrow, polars globs and
/// duckdb globs over `*.parquet` from ever picking it up.
pub fn path_for(target: &Path) -> PathBuf {
    let name = target.file_name().unwrap_or_default().to_string_lossy();
    target.with_file_name(format!(".{name}.{}.{}.tmp", host(), std::process::id()))
}

/// Who wrote a temporary of `target_name`, read back from its file name: (host, pid).
/// Names of earlier versions (`.NAME.<pid>.tmp`) have no host and count as this host's.
pub fn owner(target_name: &str, tmp_name: &str) -> Option<(Option<String>, u32)> {
    let rest = tmp_name.strip_prefix('.')?.strip_prefix(target_name)?.strip_prefix('.')?.strip_suffix(".tmp")?;
    match rest.rsplit_once('.') {
        Some((host, pid)) => Some((Some(host.to_string()), pid.parse().ok()?)),
        None => Some((None, rest.parse().ok()?)),
    }
}

/// Whether a process with this id runs on this machine.
pub fn process_alive(pid: u32) -> bool {
    if pid == 0 || pid > i32::MAX as u32 {
        return false;
    }
    // SAFETY: signal 0 only checks that the process exists and may be signalled.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Why a temporary is stale, or None when its owner may still be writing it.
fn stale_reason(host_of: Option<&str>, pid: u32, modified: Option<SystemTime>) -> Option<String> {
    let here = host_of.is_none_or(|h| h == host());
    if here {
        if pid == std::process::id() {
            // Ours: only a leftover of an earlier write in this process, which is gone by now.
            return None;
        }
        return (!process_alive(pid)).then(|| format!("process {pid} is no longer running"));
    }
    let idle = modified.and_then(|m| SystemTime::now().duration_since(m).ok()).unwrap_or_default();
    (idle >= FOREIGN_STALE_AFTER).then(|| {
        format!(
            "written on host {} by process {pid}, untouched for {:.0} hours",
            host_of.unwrap_or("?"),
            idle.as_secs_f64() / 3600.0
        )
    })
}

/// Removes a temporary: a file, or the directory of a release being built. A directory is
/// tried a few times: on a signal, the thread still filling it can add a file between
/// remove_dir_all's listing and its final rmdir.
fn remove_path(p: &Path) -> std::io::Result<()> {
    if !p.is_dir() {
        return std::fs::remove_file(p);
    }
    let mut result = std::fs::remove_dir_all(p);
    for _ in 0..10 {
        if result.is_ok() || !p.exists() {
            return Ok(());
        }
        result = std::fs::remove_dir_all(p);
    }
    result
}

/// Removes the stale temporaries of `target` (same directory, same final name; files, or
/// directories of a release being built) and returns how many it removed. Temporaries of live processes — another array task writing the same
/// root — are left alone.
pub fn remove_stale(target: &Path) -> usize {
    let (Some(dir), Some(name)) = (target.parent(), target.file_name()) else { return 0 };
    // A bare name (`release ... --out rel`) has the empty path as its parent.
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    let name = name.to_string_lossy();
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().to_string();
        let Some((host_of, pid)) = owner(&name, &file) else { continue };
        let modified = e.metadata().and_then(|m| m.modified()).ok();
        if let Some(why) = stale_reason(host_of.as_deref(), pid, modified) {
            let p = e.path();
            if remove_path(&p).is_ok() {
                tracing::info!("removed stale temporary {} ({why})", p.display());
                removed += 1;
            }
        }
    }
    removed
}

/// Every temporary under `dir` (not recursive), with whether it is stale: for `inspect`.
pub fn list(dir: &Path) -> Vec<(PathBuf, Option<String>)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut out = Vec::new();
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().to_string();
        if !(file.starts_with('.') && file.ends_with(".tmp")) {
            continue;
        }
        // The target is a part or a manifest: its name ends at the last `.parquet` or `.json`.
        let inner = &file[1..file.len() - 4];
        let Some(end) = [".parquet", ".json"].iter().filter_map(|x| inner.rfind(x).map(|i| i + x.len())).max() else {
            continue;
        };
        let target = &inner[..end];
        let Some((host_of, pid)) = owner(target, &file) else { continue };
        let modified = e.metadata().and_then(|m| m.modified()).ok();
        out.push((e.path(), stale_reason(host_of.as_deref(), pid, modified)));
    }
    out.sort();
    out
}

/// The temporary of one atomic write: made beside its target after removing the target's
/// stale temporaries, registered so a terminating signal removes it, and on drop either
/// renamed into place ([`Temporary::commit`]) or removed.
pub struct Temporary {
    target: PathBuf,
    tmp: PathBuf,
}

impl Temporary {
    pub fn new(target: &Path) -> Temporary {
        remove_stale(target);
        let tmp = path_for(target);
        IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner()).insert(tmp.clone());
        Temporary { target: target.to_path_buf(), tmp }
    }

    /// Where to write.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// The file it becomes.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Renames the finished temporary onto its target.
    pub fn commit(self) -> anyhow::Result<()> {
        use anyhow::Context;
        std::fs::rename(&self.tmp, &self.target)
            .with_context(|| format!("renaming {} to {}", self.tmp.display(), self.target.display()))
        // Drop then finds nothing to remove.
    }
}

impl Drop for Temporary {
    fn drop(&mut self) {
        // After a commit the file is gone from here; otherwise the write failed.
        let _ = std::fs::remove_file(&self.tmp);
        IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner()).remove(&self.tmp);
    }
}

/// Registers a temporary directory (a release being built) so that a terminating signal
/// removes it; [`untrack`] once it is renamed into place or removed.
pub fn track(dir: &Path) {
    IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner()).insert(dir.to_path_buf());
}

pub fn untrack(dir: &Path) {
    IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner()).remove(dir);
}

/// Renames a tracked directory into place with `rename`, excluding the signal thread: the
/// rename runs only while the directory is still registered, under the registry's lock. A
/// signal thread that took the registry first is removing the directory file by file, and a
/// rename in the middle would carry the half-removed directory into place as a release.
pub fn commit_tracked(dir: &Path, rename: impl FnOnce() -> anyhow::Result<()>) -> anyhow::Result<()> {
    let mut in_flight = IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner());
    if !in_flight.contains(dir) {
        anyhow::bail!("{} is being removed: the process is stopping", dir.display());
    }
    rename()?;
    in_flight.remove(dir);
    Ok(())
}

/// Set once a terminating signal is being handled: the process is about to exit, and errors
/// of the work the signal interrupts (a file whose directory was just removed) are not news.
static STOPPING: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether a terminating signal is being handled (the signal thread exits the process soon).
pub fn stopping() -> bool {
    STOPPING.load(std::sync::atomic::Ordering::SeqCst)
}

/// Removes every temporary in flight (on a terminating signal); returns how many.
pub fn remove_in_flight() -> usize {
    let set = std::mem::take(&mut *IN_FLIGHT.lock().unwrap_or_else(|e| e.into_inner()));
    set.iter().filter(|p| remove_path(p).is_ok()).count()
}

/// On SIGTERM, SIGINT or SIGHUP: remove the temporaries in flight, say so, and exit with
/// 128 + the signal number. Finished parts stay; a rerun resumes after them.
pub fn exit_on_signals() -> std::io::Result<()> {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let mut signals = signal_hook::iterator::Signals::new([SIGTERM, SIGINT, SIGHUP])?;
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        if let Some(sig) = signals.forever().next() {
            let name = match sig {
                SIGTERM => "SIGTERM",
                SIGINT => "SIGINT",
                _ => "SIGHUP",
            };
            STOPPING.store(true, std::sync::atomic::Ordering::SeqCst);
            let n = remove_in_flight();
            eprintln!(
                "unitedvln: stopped by {name}; removed {n} unfinished temporary file{}. Finished parts are kept: rerun the same command to resume.",
                if n == 1 { "" } else { "s" }
            );
            std::process::exit(128 + sig);
        }
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_the_signal_thread_took_is_never_renamed_into_place() {
        let root = tempfile::tempdir().unwrap();
        let (a, b) = (root.path().join("a"), root.path().join("b"));
        for d in [&a, &b] {
            std::fs::create_dir(d).unwrap();
            std::fs::write(d.join("f"), b"x").unwrap();
            track(d);
        }
        // `a` is committed first; then the registry is taken as the signal thread takes it.
        commit_tracked(&a, || Ok(std::fs::rename(&a, root.path().join("a-out"))?)).unwrap();
        let taken = std::mem::take(&mut *IN_FLIGHT.lock().unwrap());
        assert!(taken.contains(&b) && !taken.contains(&a));
        let mut renamed = false;
        let r = commit_tracked(&b, || {
            renamed = true;
            Ok(())
        });
        assert!(r.is_err() && !renamed);
        assert!(root.path().join("a-out/f").is_file());
    }

    #[test]
    fn owner_reads_host_and_pid_back() {
        let t = "part-00000-of-00001.parquet";
        assert_eq!(
            owner(t, ".part-00000-of-00001.parquet.node-7.cluster.4242.tmp"),
            Some((Some("node-7.cluster".into()), 4242))
        );
        assert_eq!(owner(t, ".part-00000-of-00001.parquet.99.tmp"), Some((None, 99)));
        assert_eq!(owner(t, ".part-00001-of-00001.parquet.h.99.tmp"), None);
        assert_eq!(owner(t, "part-00000-of-00001.parquet"), None);
        let p = path_for(Path::new("/x/part-00000-of-00001.parquet"));
        let n = p.file_name().unwrap().to_string_lossy().to_string();
        assert_eq!(owner(t, &n), Some((Some(host().to_string()), std::process::id())));
    }

    #[test]
    fn liveness() {
        assert!(process_alive(std::process::id()));
        assert!(!process_alive(0));
        assert!(!process_alive(i32::MAX as u32));
    }
}
