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

/// The checks of a bf16 run with queries, whatever its dataset and cameras: `a` trained
/// uninterrupted and `b` killed after 2 steps then resumed write the same step-4 checkpoint
/// (bf16 weights, f32 masters and moments, bit for bit) and metrics; the export of `a`
/// verifies bit-exactly and is bf16; `predict` from it on `dataset` (episode 1, frame 5) gives
/// the training-time bf16 model's chunk bit for bit. `run` trains with the given `--set`s.
fn check_bf16_run(
    tmp: &Path,
    dataset: &str,
    run: impl Fn(&Path, &[&str]) -> std::process::Output,
    k: usize,
) {
    let (a, b) = (tmp.join("a"), tmp.join("b"));
    ok(&run(&a, &[]), "finetune bf16");
    ok(
        &run(&b, &["--stop-after", "2"]),
        "finetune bf16 --stop-after 2",
    );
    ok(&run(&b, &["--resume"]), "finetune bf16 --resume");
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
    assert_eq!(m["robust_wam.queries"].dims()[0], k, "K query tokens");
    let o = load(&a.join("checkpoints/000004/training_state/optimizer.safetensors"));
    assert_eq!(o["adamw.master.robust_wam.queries"].dtype(), DType::F32);
    assert_eq!(o["adamw.m.robust_wam.queries"].dtype(), DType::F32);

    // export verifies itself (actions of the export = the training-time model's, bit for bit)
    let ex = tmp.join("export");
    let log = ok(&export_last(&a, &ex, &[]), "export");
    assert!(log.contains("max |Δ| = 0e0"), "{log}");
    let w = load(&ex.join("model.safetensors"));
    assert!(w.values().all(|t| t.dtype() == DType::BF16));

    // predict from the export = the training-time bf16 model on the same dataset frame
    let out = tmp.join("p.json");
    let o = bin()
        .arg("predict")
        .arg("--checkpoint")
        .arg(&ex)
        .args(["--dataset", dataset])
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
    let ds = robust_wam::data::LeRobotDataset::open(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join(dataset),
    )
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

#[test]
fn bf16_run_resumes_exactly_exports_and_predicts_like_the_training_time_model() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    extract_tiny_targets(&tg);
    let run = |out: &Path, extra: &[&str]| finetune_tiny(&sets(&tg, out), extra);
    check_bf16_run(tmp.path(), "tests/fixtures/datasets/mw-v30-image", run, 8);
}

/// The Done-when of issue 10 at tiny scale: bf16 with queries on a 3-camera **video** dataset
/// (`mw-v30-video-3cam`: AV1 corner, mirrored corner and gripper, 96×96 resized to 64×64;
/// K = T_f × C = 4 × 3 = 12) trains, resumes exactly, exports and predicts like the
/// training-time model.
#[test]
fn bf16_three_camera_video_run_resumes_exactly_exports_and_predicts() {
    const DS: &str = "tests/fixtures/datasets/mw-v30-video-3cam";
    const CAMS: &str =
        "[observation.images.corner,observation.images.corner_mirror,observation.images.gripper]";
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    // every 2nd frame halves the extraction; with Δ = 2 the windows starting on stored
    // frames have all their targets stored, and training uses only those
    let o = bin()
        .args(["extract-targets", "--dataset", DS, "--frame-stride", "2"])
        .args([
            "--teacher",
            "tests/fixtures/dinov3/tiny_a",
            "--progress",
            "none",
        ])
        .arg("--out")
        .arg(&tg)
        .output()
        .unwrap();
    ok(&o, "extract-targets (3 cameras)");
    let run = |out: &Path, extra: &[&str]| {
        let mut s = sets(&tg, out);
        s.push(format!("data.dataset={DS}"));
        s.push(format!("data.video_cameras={CAMS}"));
        s.push(format!("robust.cameras={CAMS}"));
        finetune_tiny(&s, extra)
    };
    check_bf16_run(tmp.path(), DS, run, 12);
}
