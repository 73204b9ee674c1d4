//! Embeds the source commit (`UNITEDVLN_SOURCE_COMMIT`) that release manifests record:
//! the commit id, with `-dirty` when tracked files differ from it, or `unknown` outside a
//! git checkout (a crate tarball, a CI copy without `.git`). Only release manifests and
//! `--version` read it; dataset manifests and config hashes do not, so datasets written by
//! two commits of the same version stay byte-identical.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    // GIT_OPTIONAL_LOCKS=0: `git status` must not refresh the index, whose change would make
    // cargo rerun this script (and rebuild the crate) on every build.
    let out = Command::new("git").args(args).env("GIT_OPTIONAL_LOCKS", "0").output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(id) if !id.is_empty() => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{id}-dirty")
            } else {
                id
            }
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=UNITEDVLN_SOURCE_COMMIT={commit}");
    // Rerun when the commit moves (HEAD, the branch it names, packed refs), when files are
    // staged (the index), and when tracked sources change (the dirty flag).
    println!("cargo:rerun-if-changed=build.rs");
    for p in ["src", "schemas", "shaders", "Cargo.toml", "Cargo.lock"] {
        println!("cargo:rerun-if-changed={p}");
    }
    let mut git_paths = vec!["HEAD".to_string(), "packed-refs".to_string(), "index".to_string()];
    if let Some(branch) = git(&["symbolic-ref", "-q", "HEAD"]) {
        git_paths.push(branch);
    }
    for p in git_paths {
        // A path that does not exist would make cargo rerun this script on every build.
        if let Some(path) = git(&["rev-parse", "--git-path", &p]).filter(|p| std::path::Path::new(p).exists()) {
            println!("cargo:rerun-if-changed={path}");
        }
    }
}
