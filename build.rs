//! Embeds the git revision of the checkout (or `unknown` outside one) as
//! `QUADBATCH_GIT_REVISION`, for the metadata of recorded datasets: `HEAD`'s commit, with
//! `-dirty` when tracked files differ from it.
//!
//! The script must not write to the repository: a plain `git status` refreshes and rewrites
//! `.git/index`, and a build script watching that file then reran on every build, recompiling
//! the crate for nothing. `--no-optional-locks` keeps `git status` read-only, and the script
//! watches only what changes its answer: the file `HEAD`, the ref it names (loose or packed),
//! and the sources the crate is built from (an edit there is what turns a build dirty).

use std::path::{Path, PathBuf};
use std::process::Command;

/// Output of `git ARGS` without its trailing newline, or `None` outside a checkout or
/// without git.
fn git(args: &[&str]) -> Option<String> {
    let o = Command::new("git")
        .arg("--no-optional-locks")
        .args(args)
        .output()
        .ok()
        .filter(|o| o.status.success())?;
    Some(String::from_utf8(o.stdout).ok()?.trim_end().to_string())
}

/// Emits `rerun-if-changed` for `path` if it exists: Cargo reruns a script on every build for
/// a watched path that is missing.
fn watch(path: &Path) {
    if path.exists() {
        println!("cargo:rerun-if-changed={}", path.display());
    }
}

fn main() {
    let rev = git(&["rev-parse", "HEAD"]).filter(|s| !s.is_empty());
    let dirty =
        git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
    let value = match rev {
        Some(r) if dirty => format!("{r}-dirty"),
        Some(r) => r,
        None => "unknown".into(),
    };
    println!("cargo:rustc-env=QUADBATCH_GIT_REVISION={value}");

    // The crate's own inputs; naming any path replaces Cargo's default of the whole package.
    for p in ["build.rs", "Cargo.toml", "Cargo.lock", "src", "shaders"] {
        watch(Path::new(p));
    }
    // In a linked worktree `.git` is a file: ask git where HEAD and the refs live.
    let dir = |flag: &str| git(&["rev-parse", "--path-format=absolute", flag]).map(PathBuf::from);
    if let (Some(git_dir), Some(common)) = (dir("--git-dir"), dir("--git-common-dir")) {
        watch(&git_dir.join("HEAD"));
        if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"]) {
            let loose = common.join(r);
            if loose.exists() {
                watch(&loose);
            } else if let Some(parent) = loose.parent() {
                // Only packed so far: the next commit writes the loose file here.
                watch(parent);
            }
        }
        watch(&common.join("packed-refs"));
    }
}
