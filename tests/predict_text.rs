//! umT5 text end to end, with the tiny umT5 of the reference fixtures (d_model 64): encode-text
//! writes the cache of the dataset's tasks → finetune reads it (`data.text: umt5_cache`) →
//! export → predict reads the cache, and with `--text-encoder` embeds the instruction on the fly
//! (the same numbers for the same task up to the cache's bf16 rounding; a new instruction works
//! only with the encoder).

use std::path::Path;

use common::{bin, export_last, finetune_tiny, ok};

mod common;

fn actions(p: &Path) -> Vec<f64> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()))
        .collect()
}

#[test]
fn umt5_cache_in_finetune_and_predict_and_on_the_fly_encoding() {
    let tmp = tempfile::tempdir().unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let text = tmp.path().join("text");
    let o = bin()
        .args([
            "encode-text",
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--text-encoder",
            "tests/fixtures/umt5/model.safetensors",
            "--tokenizer",
            "tests/fixtures/umt5/tokenizer",
            "--dtype",
            "f32",
            "--format",
            "safetensors",
            "--progress",
            "none",
            "--out",
        ])
        .arg(&text)
        .output()
        .unwrap();
    ok(&o, "encode-text");
    // the tiny FastWAM with the tiny umT5's width
    let m = std::fs::read_to_string(root.join("configs/robust_tiny_model.yaml")).unwrap();
    let m = m.replace("text_dim: 32", "text_dim: 64");
    let mcfg = tmp.path().join("model.yaml");
    std::fs::write(&mcfg, m).unwrap();
    let run = tmp.path().join("run");
    let o = finetune_tiny(
        &[
            format!("model.config={}", mcfg.display()),
            format!("data.text={{kind: umt5_cache, dir: {}}}", text.display()),
            "data.text_len=128".into(),
            "robust.ablation=baseline".into(),
            format!("train.output_dir={}", run.display()),
            "train.steps=1".into(),
            "train.save_every=1".into(),
        ],
        &[],
    );
    ok(&o, "finetune");
    let spec = std::fs::read_to_string(run.join("policy.json")).unwrap();
    assert!(spec.contains("umt5_cache"), "{spec}");
    let ex = tmp.path().join("export");
    ok(&export_last(&run, &ex, &[]), "export");
    // the export holds the embeddings of the dataset's tasks, named relative to itself
    let pj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ex.join("policy.json")).unwrap()).unwrap();
    assert_eq!(pj["text"]["dir"], "text_embeds", "{pj}");
    assert!(std::fs::read_dir(ex.join("text_embeds")).unwrap().count() > 0);
    let predict = |extra: &[&str], out: &Path| {
        bin()
            .args(["predict", "--checkpoint"])
            .arg(&ex)
            .args(["--dataset", "tests/fixtures/datasets/mw-v30-image"])
            .args(["--episode", "2", "--frame", "4"])
            .args(extra)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    let (pc, pe) = (tmp.path().join("cache.json"), tmp.path().join("enc.json"));
    ok(&predict(&[], &pc), "predict (cache)");
    let enc = [
        "--text-encoder",
        "tests/fixtures/umt5/model.safetensors",
        "--tokenizer",
        "tests/fixtures/umt5/tokenizer",
    ];
    ok(&predict(&enc, &pe), "predict (encoder)");
    let (a, b) = (actions(&pc), actions(&pe));
    assert_eq!(a.len(), 32);
    let d = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    // the cache stores bf16 (the reference's format), the encoder here runs in f32
    assert!(d < 5e-3, "cache vs on-the-fly encoder: max |Δ| {d}");
    // a rewritten instruction: not in the cache (named, with the fix), fine with the encoder
    let new = ["--prompt", "reach the red goal, carefully"];
    let o = predict(&new, &tmp.path().join("x.json"));
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("encode-text") && e.contains("t5_len128"), "{e}");
    let mut both = new.to_vec();
    both.extend(enc);
    ok(
        &predict(&both, &tmp.path().join("y.json")),
        "predict (new prompt)",
    );
    assert_ne!(actions(&tmp.path().join("y.json")), b);
}
