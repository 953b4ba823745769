//! `model.dtype: bf16` through the binary on the tiny pipeline (extract-targets → finetune with
//! queries → export → predict): a run killed after 2 steps (`--stop-after`) and resumed writes
//! the same checkpoint as an uninterrupted one, tensor for tensor (bf16 compute weights, f32
//! masters and moments); `export` of the bf16 run verifies bit-exactly; `predict` from the bf16
//! export gives the same chunk as the training-time model (the checkpoint's bf16 WAM and
//! queries, sampled in bf16 as it was trained).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{bin, export_last, extract_tiny_targets, finetune_tiny, ok};
use robust_wam::policy::PolicyInput;

mod common;

fn sets(targets: &Path, out: &Path) -> Vec<String> {
    vec![
        format!("data.targets={}", targets.display()),
        format!("train.output_dir={}", out.display()),
        "model.dtype=bf16".into(),
        "train.steps=4".into(),
        "train.save_every=2".into(),
        "train.log_every=1".into(),
    ]
}

fn load(p: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .into_iter()
        .map(f32::to_bits)
        .collect()
}

fn same_tensors(a: &Path, b: &Path) {
    let (ta, tb) = (load(a), load(b));
    assert_eq!(ta.len(), tb.len(), "{}", a.display());
    for (k, x) in &ta {
        let y = &tb[k];
        assert_eq!(x.dtype(), y.dtype(), "{k}");
        if x.dtype() == DType::I64 {
            assert_eq!(
                x.to_vec1::<i64>().unwrap(),
                y.to_vec1::<i64>().unwrap(),
                "{k}"
            );
        } else {
            assert_eq!(bits(x), bits(y), "{k} differs after the resume");
        }
    }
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
fn bf16_run_resumes_exactly_exports_and_predicts_like_the_training_time_model() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    extract_tiny_targets(&tg);
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    ok(&finetune_tiny(&sets(&tg, &a), &[]), "finetune bf16");
    ok(
        &finetune_tiny(&sets(&tg, &b), &["--stop-after", "2"]),
        "finetune bf16 --stop-after 2",
    );
    ok(
        &finetune_tiny(&sets(&tg, &b), &["--resume"]),
        "finetune bf16 --resume",
    );
    assert_eq!(losses(&a), losses(&b), "metrics of the resumed run");
    assert_eq!(losses(&a).len(), 4);
    for f in ["model.safetensors", "training_state/optimizer.safetensors"] {
        same_tensors(
            &a.join("checkpoints/000004").join(f),
            &b.join("checkpoints/000004").join(f),
        );
    }
    let m = load(&a.join("checkpoints/000004/model.safetensors"));
    assert!(m.values().all(|t| t.dtype() == DType::BF16));
    let o = load(&a.join("checkpoints/000004/training_state/optimizer.safetensors"));
    assert_eq!(o["adamw.master.robust_wam.queries"].dtype(), DType::F32);
    assert_eq!(o["adamw.m.robust_wam.queries"].dtype(), DType::F32);

    // export verifies itself (actions of the export = the training-time model's, bit for bit)
    let ex = tmp.path().join("export");
    let log = ok(&export_last(&a, &ex, &[]), "export");
    assert!(log.contains("max |Δ| = 0e0"), "{log}");
    let w = load(&ex.join("model.safetensors"));
    assert!(w.values().all(|t| t.dtype() == DType::BF16));

    // predict from the export = the training-time bf16 model on the same dataset frame
    let out = tmp.path().join("p.json");
    let o = bin()
        .arg("predict")
        .arg("--checkpoint")
        .arg(&ex)
        .args(["--episode", "1", "--frame", "5", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    ok(&o, "predict");
    let pj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let ours: Vec<f32> = pj["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect();
    assert_eq!(ours.len(), 8 * 4);
    assert!(ours.iter().all(|x| x.is_finite()));
    let ds = robust_wam::data::LeRobotDataset::open(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/datasets/mw-v30-image"
    )))
    .unwrap();
    let tp = common::training_time_policy(&a, DType::BF16);
    let mut images = BTreeMap::new();
    for cam in tp.cameras() {
        images.insert(cam.clone(), ds.frames(1, cam, &[5]).unwrap().remove(0));
    }
    let (s, sd) = ds.column_f32(1, "observation.state").unwrap();
    let input = PolicyInput {
        images,
        state: s[5 * sd..6 * sd].to_vec(),
        prompt: ds.episode(1).unwrap().tasks[0].clone(),
        seed: 42,
    };
    let want = tp.infer(&input).unwrap();
    assert_eq!(
        want.actions.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        ours.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        "predict from the bf16 export differs from the training-time bf16 model"
    );
}
