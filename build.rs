//! Records the git commit for `robust-wam --version` (`ROBUST_WAM_GIT_HASH`). Outside a git
//! checkout (a crates.io tarball) or without `git` on PATH, the hash is `unknown`.

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    if !out.status.success() {
        return None;
    }
    let s = String::from_utf8(out.stdout).ok()?.trim().to_string();
    (!s.is_empty()).then_some(s)
}

fn main() {
    let hash = git(&["rev-parse", "--short=12", "HEAD"]);
    // rebuild when HEAD moves (a worktree's HEAD lives in its own git dir, refs in the common one)
    for p in ["HEAD", "refs/heads", "packed-refs"] {
        if let Some(path) = git(&["rev-parse", "--git-path", p]) {
            if std::path::Path::new(&path).exists() {
                println!("cargo:rerun-if-changed={path}");
            }
        }
    }
    println!("cargo:rerun-if-changed=build.rs");
    println!(
        "cargo:rustc-env=ROBUST_WAM_GIT_HASH={}",
        hash.as_deref().unwrap_or("unknown")
    );
}
