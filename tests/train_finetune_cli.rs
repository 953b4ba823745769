//! `robust-wam finetune` end to end on the committed dataset: extract-targets with the tiny
//! DINOv3 → finetune (tiny config, the full method) run twice: straight through, and stopped
//! after 2 steps then `--resume`d; the two metrics.jsonl files hold the same losses, bit for
//! bit. Also: a second fresh run into the same directory is refused.

use std::path::Path;

mod common;

fn finetune(targets: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    common::finetune_tiny(
        &[
            format!("data.targets={}", targets.display()),
            format!("train.output_dir={}", out.display()),
            "train.steps=4".into(),
            "train.log_every=1".into(),
            "train.save_every=2".into(),
        ],
        extra,
    )
}

fn losses(run: &Path) -> Vec<(u64, u64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["loss"].as_f64().unwrap().to_bits(),
            )
        })
        .collect()
}

#[test]
fn finetune_resume_matches_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    common::extract_tiny_targets(&tg);
    let a = tmp.path().join("a");
    let o = finetune(&tg, &a, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let b = tmp.path().join("b");
    let o = finetune(&tg, &b, &["--stop-after", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(losses(&b).len(), 2);
    let o = finetune(&tg, &b, &[]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--resume"), "{e}");
    let o = finetune(&tg, &b, &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let la = losses(&a);
    assert_eq!(la.len(), 4);
    assert_eq!(la, losses(&b));
    let cfg = std::fs::read_to_string(a.join("config.yaml")).unwrap();
    assert!(
        cfg.contains("kind: stand_in") && cfg.contains("t_f: 4"),
        "{cfg}"
    );
    assert!(a.join("loss_curve.png").exists());
    let m: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(a.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert!(m["loss_align"].as_f64().unwrap() > 0.0);
    // export: the WAM + queries, no head, no training state
    let ex = tmp.path().join("export");
    let o = common::bin()
        .args(["export", "--checkpoint"])
        .arg(a.join("checkpoints/last"))
        .arg("--out")
        .arg(&ex)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let so = String::from_utf8_lossy(&o.stdout);
    assert!(so.contains("dropped robust_wam.align_head.weight"), "{so}");
    let t = candle_core::safetensors::load(ex.join("model.safetensors"), &candle_core::Device::Cpu)
        .unwrap();
    assert_eq!(t["robust_wam.queries"].dims(), [8, 32]);
    assert!(!t.contains_key("robust_wam.align_head.weight"));
    assert_eq!(t.len(), 140);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ex.join("robust_wam.json")).unwrap())
            .unwrap();
    assert_eq!(
        meta["positions"],
        serde_json::json!([1.0, 1.0, 3.0, 3.0, 5.0, 5.0, 7.0, 7.0])
    );
    // refuses to overwrite an export
    let o = common::bin()
        .args(["export", "--checkpoint"])
        .arg(a.join("checkpoints/last"))
        .arg("--out")
        .arg(&ex)
        .output()
        .unwrap();
    assert!(!o.status.success());
}
