//! Hostile input against every reader of untrusted files (issue 11): crafted `.pt` archives,
//! dataset path traversal, damaged episode tables, targets directories, and a seeded mutation
//! fuzzer over valid fixtures. Each hostile file is built here; nothing large is committed.
//!
//! Probes that once aborted the process or took gigabytes run in a child process of this test
//! binary under an address-space limit (`ulimit -v`), so a regression shows up as a failed
//! child (abort, out of memory) with the reader's last words, not as a dead test runner.

mod common;

#[path = "hostile/dataset.rs"]
mod dataset;
#[path = "hostile/fuzz.rs"]
mod fuzz;
#[path = "hostile/pt.rs"]
mod pt;
#[path = "hostile/targets.rs"]
mod targets;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// Address space allowed to a child probe. The reader needs a few MiB for these files; the
/// old reader asked for 1 TiB, 1.2 GB and 3.8 GB.
pub const CHILD_LIMIT_MIB: u64 = 1024;

/// What a child probe reported.
pub struct ChildRun {
    /// Exit status was success.
    pub ok: bool,
    /// stdout + stderr.
    pub output: String,
    /// Wall time.
    pub elapsed: Duration,
}

/// Run `child_entry` of this test binary with `HOSTILE_CHILD=mode` and `HOSTILE_ARG=arg`
/// under a `limit_mib` address-space limit and a 120 s timeout.
pub fn run_child(mode: &str, arg: &Path, limit_mib: u64) -> ChildRun {
    let exe = std::env::current_exe().expect("test binary path");
    let start = Instant::now();
    let out = Command::new("timeout")
        .args(["120", "sh", "-c", "ulimit -v \"$0\" && exec \"$@\""])
        .arg((limit_mib * 1024).to_string())
        .arg(exe)
        .args(["child_entry", "--exact", "--nocapture", "--test-threads=1"])
        .env("HOSTILE_CHILD", mode)
        .env("HOSTILE_ARG", arg)
        .output()
        .expect("spawn the child probe");
    let output = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    ChildRun {
        ok: out.status.success(),
        output,
        elapsed: start.elapsed(),
    }
}

/// Entry point of the child probes ([`run_child`]); without `HOSTILE_CHILD` it does nothing
/// (it is not a test of its own).
#[test]
fn child_entry() {
    let Ok(mode) = std::env::var("HOSTILE_CHILD") else {
        return;
    };
    let arg = std::path::PathBuf::from(std::env::var("HOSTILE_ARG").expect("HOSTILE_ARG"));
    match mode.as_str() {
        "pt" => pt::child(&arg),
        "fuzz" => fuzz::child(&arg),
        other => panic!("unknown child mode {other}"),
    }
}
