//! GE-Act parity against the reference's own numbers (tests/fixtures/geact, copied from
//! shared/fixtures/geact: Genie-Envisioner 7e007c7, diffusers 0.32.0, CPU float32).
//! Tolerances (the fixture README): outputs atol = rtol = 1e-4; gradients atol 1e-5, rtol 1e-3.

use std::path::PathBuf;

use candle_core::Device;
use robust_wam::wam::geact::fixture;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/geact")
}

fn run(case: &str) {
    let cmp = fixture::run_case(&dir(), case, 1e-4, &Device::Cpu).unwrap();
    let mut bad = vec![];
    for c in &cmp {
        println!(
            "{case}: {:<44} max_abs {:.3e} max_rel {:.3e} {}",
            c.name,
            c.max_abs,
            c.max_rel,
            if c.pass { "ok" } else { "FAIL" }
        );
        if !c.pass {
            bad.push(c.name.clone());
        }
    }
    assert!(!cmp.is_empty());
    assert!(bad.is_empty(), "{case}: {bad:?} outside tolerance");
}

#[test]
fn joint_forward() {
    run("joint_forward");
}

#[test]
fn training_loss() {
    run("training_loss");
}

#[test]
fn robust_training_loss() {
    run("robust_training_loss");
}

#[test]
fn action_sampling() {
    run("action_sampling");
}
