//! The tiny GE-Act pipeline through the CLI, as a user runs it: extract-targets (tiny DINOv3)
//! → finetune (configs/robust_geact_tiny.yaml: K = 8 queries, random-init tiny GE-Act, the
//! fixture's LTX VAE) → an interrupted run resumed to the end equals the uninterrupted run bit
//! for bit → export (+ the reference's diffusers `transformer/`) → predict → serve to the stock
//! openpi-client, whose first chunk equals predict's.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use common::{bin, extract_tiny_targets, ok, serve_matches_predict, venv_python};

mod common;

fn finetune(tg: &Path, run: &Path, steps: u64, extra: &[&str]) -> std::process::Output {
    bin()
        .args([
            "finetune",
            "--config",
            "configs/robust_geact_tiny.yaml",
            "--progress",
            "none",
            "--set",
        ])
        .arg(format!("data.targets={}", tg.display()))
        .arg("--set")
        .arg(format!("train.output_dir={}", run.display()))
        .args(["--set", &format!("train.steps={steps}")])
        .args(["--set", "train.save_every=2", "--set", "train.log_every=1"])
        .args(extra)
        .output()
        .unwrap()
}

fn weights(run: &Path) -> BTreeMap<String, Tensor> {
    candle_core::safetensors::load(run.join("checkpoints/last/model.safetensors"), &Device::Cpu)
        .unwrap()
        .into_iter()
        .collect()
}

#[test]
fn tiny_geact_trains_resumes_exports_predicts_and_serves() {
    let python = venv_python();
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    extract_tiny_targets(&tg);

    // uninterrupted: 6 steps
    let full = tmp.path().join("full");
    let o = finetune(&tg, &full, 6, &[]);
    let log = ok(&o, "finetune (6 steps)");
    assert!(
        log.contains("geact") || full.join("train.log").exists(),
        "{log}"
    );
    // interrupted after 3 (a time budget), resumed to 6
    let part = tmp.path().join("part");
    ok(
        &finetune(&tg, &part, 6, &["--stop-after", "3"]),
        "finetune --stop-after 3",
    );
    ok(&finetune(&tg, &part, 6, &["--resume"]), "finetune --resume");
    let (a, b) = (weights(&full), weights(&part));
    assert_eq!(a.len(), b.len());
    assert!(a.contains_key("robust_wam.queries"), "{:?}", a.keys());
    assert!(a
        .keys()
        .any(|k| k.starts_with("action_blocks.") || k.contains("action")));
    for (k, t) in &a {
        let u = &b[k];
        let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = u.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "`{k}` differs between the resumed and the uninterrupted run"
        );
    }
    // the metrics of the resumed steps equal the uninterrupted run's
    let losses = |run: &Path| -> Vec<String> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                format!("{} {}", v["step"], v["loss"])
            })
            .collect()
    };
    assert_eq!(losses(&full), losses(&part));
    let policy: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(full.join("policy.json")).unwrap()).unwrap();
    assert_eq!(policy["family"], "geact");
    assert!(
        policy["action_stats"]["q01"].is_array(),
        "GE-Act normalises by q01/q99"
    );

    // export, with the reference's diffusers directory
    let ex = tmp.path().join("export");
    let o = bin()
        .args(["export", "--reference-pt", "--checkpoint"])
        .arg(&full)
        .arg("--out")
        .arg(&ex)
        .output()
        .unwrap();
    let log = ok(&o, "export");
    assert!(log.contains("max |Δ| = 0e0"), "{log}");
    for f in [
        "model.safetensors",
        "policy.json",
        "robust_wam.json",
        "model_config.yaml",
        "vae/config.json",
        "transformer/config.json",
        "transformer/diffusion_pytorch_model.safetensors",
    ] {
        assert!(ex.join(f).is_file(), "the export lacks {f}");
    }
    // the reference's directory loads into the model strictly (diffusers keys)
    let cfg = robust_wam::wam::geact::policy::read_config(&ex.join("model_config.yaml")).unwrap();
    robust_wam::wam::geact::checkpoint::load_dir(
        &ex.join("transformer"),
        Some(&cfg.dit),
        &Device::Cpu,
        candle_core::DType::F32,
    )
    .unwrap();

    // predict on a dataset frame: 8 rows of 4 actions, the ground truth one step ahead
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&ex)
        .args([
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--episode",
            "1",
            "--frame",
            "3",
        ])
        .output()
        .unwrap();
    let log = ok(&o, "predict");
    assert!(log.contains("actions [8 x 4]"), "{log}");

    // serve → stock openpi-client; the served chunk equals predict's
    serve_matches_predict(&python, &ex, tmp.path(), 8 * 4);
}

/// GE-Act's own text path: `encode-text --encoder t5` (the tiny T5 of tests/fixtures/t5) writes
/// the cache, `finetune` reads it (`data.text: {kind: t5_cache}`, its masks reach the DiT's
/// padding bias), `export` copies the dataset's embeddings, `predict` reads them back; a task
/// without an embedding is refused naming the encode-text command.
#[test]
fn tiny_geact_trains_on_t5_states() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("t5");
    let o = bin()
        .args([
            "encode-text",
            "--encoder",
            "t5",
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--text-encoder",
            "tests/fixtures/t5/tiny",
            "--context-len",
            "8",
            "--out",
        ])
        .arg(&cache)
        .output()
        .unwrap();
    ok(&o, "encode-text --encoder t5");
    let run = tmp.path().join("run");
    let o = bin()
        .args([
            "finetune",
            "--config",
            "configs/robust_geact_tiny.yaml",
            "--progress",
            "none",
            "--set",
            "robust.ablation=baseline",
            "--set",
            "train.steps=2",
            "--set",
        ])
        .arg(format!(
            "data.text={{kind: t5_cache, dir: {}}}",
            cache.display()
        ))
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    ok(&o, "finetune on T5 states");
    let ex = tmp.path().join("export");
    let o = bin()
        .args(["export", "--checkpoint"])
        .arg(&run)
        .arg("--out")
        .arg(&ex)
        .output()
        .unwrap();
    ok(&o, "export");
    let n = std::fs::read_dir(ex.join("text_embeds")).unwrap().count();
    assert_eq!(n, 3, "the export holds the 3 tasks' T5 embeddings");
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&ex)
        .args(["--dataset", "tests/fixtures/datasets/mw-v30-image"])
        .output()
        .unwrap();
    ok(&o, "predict");
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&ex)
        .args([
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--prompt",
            "a task nobody encoded",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("encode-text --encoder t5"), "{e}");
}
