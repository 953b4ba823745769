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

/// `data.stats`: a FastWAM `dataset_stats.json` (the reference's format, written here as
/// `save_dataset_stats_to_json` writes it) replaces the statistics computed from the dataset:
/// the run's policy.json carries the file's global min/max; a file whose widths do not fit the
/// dataset is refused at start naming the file and both widths, and leaves no run behind.
#[test]
fn data_stats_from_a_reference_file_replace_the_dataset_statistics() {
    let tmp = tempfile::tempdir().unwrap();
    let stats = |action_dims: usize| {
        let amin: Vec<f32> = (0..action_dims).map(|i| -2.0 - i as f32 * 0.25).collect();
        let amax: Vec<f32> = (0..action_dims).map(|i| 2.0 + i as f32 * 0.5).collect();
        let smin: Vec<f32> = (0..18).map(|i| -10.0 + i as f32).collect();
        let smax: Vec<f32> = (0..18).map(|i| 10.0 + i as f32).collect();
        let entry = |lo: &Vec<f32>, hi: &Vec<f32>| {
            serde_json::json!({
                "stepwise_min": [lo], "stepwise_max": [hi], "global_min": lo, "global_max": hi,
                "stepwise_q01": [lo], "stepwise_q99": [hi], "global_q01": lo, "global_q99": hi,
                "stepwise_mean": [lo], "stepwise_std": [hi], "global_mean": lo, "global_std": hi,
            })
        };
        serde_json::json!({
            "state": {"default": entry(&smin, &smax)},
            "action": {"default": entry(&amin, &amax)},
            "num_episodes": 9, "num_transition": 552,
        })
    };
    let good = tmp.path().join("dataset_stats.json");
    std::fs::write(&good, serde_json::to_string_pretty(&stats(4)).unwrap()).unwrap();
    let run = tmp.path().join("run");
    let sets = |file: &Path, out: &Path| {
        vec![
            "robust.ablation=baseline".to_string(),
            format!("data.stats={}", file.display()),
            format!("train.output_dir={}", out.display()),
            "train.steps=1".into(),
        ]
    };
    let o = common::finetune_tiny(&sets(&good, &run), &[]);
    common::ok(&o, "finetune with data.stats");
    let pj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("policy.json")).unwrap()).unwrap();
    let want = stats(4);
    assert_eq!(
        pj["action_stats"]["min"],
        want["action"]["default"]["global_min"]
    );
    assert_eq!(
        pj["action_stats"]["max"],
        want["action"]["default"]["global_max"]
    );
    assert_eq!(
        pj["state_stats"]["min"],
        want["state"]["default"]["global_min"]
    );
    assert_eq!(
        pj["state_stats"]["max"],
        want["state"]["default"]["global_max"]
    );

    let bad = tmp.path().join("stats_7d.json");
    std::fs::write(&bad, serde_json::to_string(&stats(7)).unwrap()).unwrap();
    let run2 = tmp.path().join("run2");
    let o = common::finetune_tiny(&sets(&bad, &run2), &[]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        e.contains("stats_7d.json") && e.contains("7 dimensions") && e.contains("has 4"),
        "{e}"
    );
    assert!(!run2.exists());
}

/// The TensorBoard event files as `tensorboard`'s own reader (EventAccumulator, from
/// `.venv-serve`, installed by `make deps`) sees them: `{tag: [[step, value], ...]}`.
fn tensorboard_scalars(dir: &Path) -> serde_json::Value {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-serve/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run `make deps` (it installs the tensorboard package)",
        py.display()
    );
    let script = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
print(json.dumps({t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}))
"#;
    let o = std::process::Command::new(py)
        .args(["-c", script])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "tensorboard reader: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn a_run_records_timestamps_a_log_tensorboard_events_and_a_drawn_loss_curve() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    common::extract_tiny_targets(&tg);
    let run = tmp.path().join("run");
    let t0 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let sets = [
        "train.tensorboard=true",
        "train.eval_every=2",
        "train.eval_samples=2",
    ];
    let mut extra: Vec<&str> = sets.iter().flat_map(|s| ["--set", *s]).collect();
    extra.extend(["--stop-after", "2"]);
    common::ok(&finetune(&tg, &run, &extra), "finetune --stop-after 2");
    extra.truncate(extra.len() - 2);
    extra.push("--resume");
    common::ok(&finetune(&tg, &run, &extra), "finetune --resume");
    let t1 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();

    // metrics.jsonl: every line has its wall-clock time, in order
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let times: Vec<f64> = lines.iter().map(|l| l["time"].as_f64().unwrap()).collect();
    assert!(times.iter().all(|t| (t0..=t1).contains(t)), "{times:?}");
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
    let train: Vec<&serde_json::Value> = lines.iter().filter(|l| l["kind"].is_null()).collect();
    let evals: Vec<&serde_json::Value> = lines.iter().filter(|l| l["kind"] == "eval").collect();
    assert_eq!(train.len(), 4);
    assert_eq!(evals.len(), 2);

    // train.log: both processes' command lines, every step line and checkpoint, UTC times
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    assert_eq!(log.matches("$ ").count(), 2, "{log}");
    assert!(log.contains("--resume"), "{log}");
    for s in 1..=4 {
        assert!(log.contains(&format!(" step:{s} loss:")), "step {s}: {log}");
    }
    assert!(
        log.contains("saved ") && log.contains("eval step:4 "),
        "{log}"
    );
    for l in log.lines() {
        let (ts, _) = l.split_once(' ').unwrap();
        assert!(
            ts.len() == 20 && ts.ends_with('Z') && ts.as_bytes()[10] == b'T',
            "{l}"
        );
    }

    // tensorboard: one event file per process, read by tensorboard's own reader; the values
    // are metrics.jsonl's (as f32)
    let tb = run.join("tensorboard");
    let files: Vec<_> = std::fs::read_dir(&tb).unwrap().collect();
    assert_eq!(files.len(), 2, "{files:?}");
    let sc = tensorboard_scalars(&tb);
    for (key, tag, src) in [
        ("loss", "train/loss", &train),
        ("loss_align", "train/loss_align", &train),
        ("lr", "train/lr", &train),
        ("eval_action_mse", "eval/eval_action_mse", &evals),
    ] {
        let got = sc[tag].as_array().unwrap_or_else(|| panic!("{tag}: {sc}"));
        assert_eq!(got.len(), src.len(), "{tag}: {got:?}");
        for (g, m) in got.iter().zip(src.iter()) {
            assert_eq!(g[0].as_u64(), m["step"].as_u64(), "{tag}");
            let want = m[key].as_f64().unwrap() as f32;
            assert_eq!(g[1].as_f64().unwrap() as f32, want, "{tag}");
        }
    }

    // loss_curve.png: a plotters chart (title, axes, legend), not the old bare lines
    let img = image::open(run.join("loss_curve.png")).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1000, 560));
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 20, "{} colours", colours.len());
}
