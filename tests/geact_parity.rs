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

#[test]
fn vae_encode() {
    run("vae_encode");
}

/// The LIBERO and AgiBot configs give exactly the reference's key list and shapes (1429
/// tensors, `real_config_param_shapes.json`, made on the meta device from the real YAMLs).
#[test]
fn real_key_lists_match_the_reference() {
    use robust_wam::wam::geact::GeActDitConfig;
    let text = std::fs::read_to_string(dir().join("real_config_param_shapes.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (name, cfg) in [
        ("libero", GeActDitConfig::libero()),
        ("agibot", GeActDitConfig::agibot()),
    ] {
        let want: std::collections::BTreeMap<String, Vec<usize>> =
            serde_json::from_value(v[name]["keys"].clone()).unwrap();
        let ours = cfg.param_shapes();
        let missing: Vec<_> = want.keys().filter(|k| !ours.contains_key(*k)).collect();
        let extra: Vec<_> = ours.keys().filter(|k| !want.contains_key(*k)).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "{name}: missing {missing:?}, extra {extra:?}"
        );
        assert_eq!(ours, want, "{name}: shapes");
        assert_eq!(
            ours.len(),
            v[name]["num_tensors"].as_u64().unwrap() as usize
        );
        assert_eq!(
            cfg.num_params() as u64,
            v[name]["num_params_total"].as_u64().unwrap()
        );
    }
}

/// The CLI detects the GE-Act layout and passes every case.
#[test]
fn parity_cli_detects_geact_and_passes() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_robust-wam"))
        .args(["parity", "--fixture-dir"])
        .arg(dir())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("GE-Act fixture"), "{text}");
    for case in [
        "joint_forward",
        "training_loss",
        "robust_training_loss",
        "action_sampling",
        "vae_encode",
    ] {
        assert!(
            text.contains(&format!("case {case} ")),
            "{case} not run:\n{text}"
        );
    }
    assert_eq!(text.matches("PASS").count(), 5, "{text}");
}
