//! `robust-wam parity` on the umT5 fixture layout (`tests/fixtures/umt5`, a copy of
//! `shared/fixtures/umt5`): passes on the committed fixture, detected from its files; fails,
//! naming the output, on a perturbed copy.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::{Device, Tensor};
use common::copy_dir;

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixture_dir() -> PathBuf {
    common::fixture("umt5", "")
}

fn parity(dir: &Path, extra: &[&str]) -> Result<Output> {
    Ok(Command::new(env!("CARGO_BIN_EXE_robust-wam"))
        .arg("parity")
        .arg("--fixture-dir")
        .arg(dir)
        .args(extra)
        .output()?)
}

#[test]
fn parity_passes_on_the_committed_umt5_fixture() -> Result<()> {
    let out = parity(&fixture_dir(), &[])?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    assert!(out.status.success(), "{stdout}\n{stderr}");
    for case in ["pad128", "short", "long", "prompts", "buckets", "cache"] {
        assert!(
            stdout.contains(&format!("case {case}:")),
            "{case}: {stdout}"
        );
    }
    assert_eq!(stdout.matches("  PASS: ").count(), 6, "{stdout}");
    for name in [
        "pad128.last_hidden_state",
        "pad128.context",
        "pad128.bf16.context",
        "short.hidden_states.2",
        "short.position_bias.1",
        "long.last_hidden_state",
        "long.bf16.last_hidden_state",
        "prompts.input_ids",
        "prompts.attention_mask",
        "prompts.json n_tokens_before_truncation",
        "prompts.context",
        "buckets.bucket",
    ] {
        assert!(stdout.contains(&format!("  {name} ")), "{name}: {stdout}");
    }
    assert!(stdout.contains("worst f32: max_abs"), "{stdout}");
    assert!(stdout.contains("worst bf16: max_abs"), "{stdout}");
    // `--family umt5` names the layout explicitly; one case runs alone.
    let one = parity(&fixture_dir(), &["--family", "umt5", "--case", "long"])?;
    let s = String::from_utf8_lossy(&one.stdout);
    assert!(one.status.success() && s.contains("case long:") && !s.contains("case pad128:"));
    Ok(())
}

#[test]
fn parity_fails_and_names_the_output_on_a_perturbed_umt5_fixture() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let fx = dir.path().join("umt5");
    copy_dir(&fixture_dir(), &fx)?;
    let path = fx.join("cases.safetensors");
    let mut t: HashMap<String, Tensor> = candle_core::safetensors::load(&path, &Device::Cpu)?;
    // 1e-3 on one element of pad128.context (10× the f32 tolerance, far below bf16's), and one
    // token id of the prompts case changed.
    let ctx = &t["pad128.context"];
    let mut bump = vec![0f32; ctx.elem_count()];
    bump[5] = 1e-3;
    let bumped = (ctx + Tensor::from_vec(bump, ctx.dims(), &Device::Cpu)?)?;
    t.insert("pad128.context".into(), bumped);
    let mut ids = t["prompts.input_ids"].to_vec2::<i64>()?;
    ids[0][3] += 1;
    t.insert("prompts.input_ids".into(), Tensor::new(ids, &Device::Cpu)?);
    candle_core::safetensors::save(&t, &path)?;

    let out = parity(&fx, &[])?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}\n{stderr}");
    assert!(!out.status.success(), "a perturbed fixture must fail");
    assert!(
        stderr.contains("pad128: pad128.context (f32 max_abs "),
        "{stderr}"
    );
    assert!(
        stderr.contains("prompts: prompts.input_ids (exact"),
        "{stderr}"
    );
    assert!(!stderr.contains("pad128.last_hidden_state"), "{stderr}");
    // The bf16 outputs are held to their own tolerance: 1e-3 there would still pass.
    assert!(stdout.contains("  FAIL: 1 of"), "{stdout}");
    Ok(())
}
