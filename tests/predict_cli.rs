//! The tiny end-to-end pipeline of the README: extract-targets → finetune (the full method and
//! the baseline ablation) → export → predict, through the binary. Checks that the export is a
//! policy directory, that its actions equal the training-time model's (export's own bit-exact
//! check, and `predict` against `Policy` built from the checkpoint in this process), that a
//! baseline export is a plain WAM checkpoint, the given-input mode, `--config` on a base model,
//! and the errors for bad observations.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{bin, export_last, extract_tiny_targets, finetune_tiny, ok};
use robust_wam::policy::PolicyInput;
use robust_wam::wam::fastwam::FastWam;

mod common;

fn finetune(targets: &Path, out: &Path, ablation: &str, extra: &[&str]) {
    let o = finetune_tiny(
        &[
            format!("data.targets={}", targets.display()),
            format!("train.output_dir={}", out.display()),
            format!("robust.ablation={ablation}"),
            "train.steps=2".into(),
            "train.save_every=2".into(),
        ],
        extra,
    );
    ok(&o, "finetune");
}

fn export(run: &Path, out: &Path, extra: &[&str]) -> String {
    ok(&export_last(run, out, extra), "export")
}

fn predict_json(args: &[&str], out: &Path) -> serde_json::Value {
    let o = bin()
        .arg("predict")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    ok(&o, "predict");
    serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap()
}

fn actions(v: &serde_json::Value) -> Vec<f32> {
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect()
}

#[test]
fn pipeline_extract_finetune_export_predict() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    extract_tiny_targets(&tg);

    // full method → export (verifies sampled actions bit-exact itself)
    let run = tmp.path().join("run");
    finetune(&tg, &run, "none", &[]);
    for f in ["policy.json", "model_config.yaml", "config.yaml"] {
        assert!(run.join(f).is_file(), "run lacks {f}");
    }
    let ex = tmp.path().join("export");
    let log = export(&run, &ex, &[]);
    assert!(log.contains("max |Δ| = 0e0"), "{log}");
    let names: Vec<String> = std::fs::read_dir(&ex)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    for f in [
        "model.safetensors",
        "policy.json",
        "model_config.yaml",
        "robust_wam.json",
    ] {
        assert!(names.iter().any(|n| n == f), "export lacks {f}: {names:?}");
    }
    assert!(
        !names.iter().any(|n| n.contains("partial")),
        "leftover partial file: {names:?}"
    );
    let keys = candle_core::safetensors::load(ex.join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(keys.contains_key("robust_wam.queries"));
    assert!(!keys.keys().any(|k| k.starts_with("robust_wam.align_head")));
    // a second export into the same place is refused
    let o = export_last(&run, &ex, &[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already holds an export"));

    // predict on a dataset frame = the training-time model through the same observation path
    let pj = predict_json(
        &[
            "--checkpoint",
            ex.to_str().unwrap(),
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--episode",
            "1",
            "--frame",
            "5",
        ],
        &tmp.path().join("p.json"),
    );
    assert_eq!(pj["horizon"], 8);
    assert_eq!(pj["action_dim"], 4);
    assert_eq!(pj["num_queries"], 8);
    assert_eq!(pj["ground_truth"].as_array().unwrap().len(), 8);
    let ours = actions(&pj);
    assert!(ours.iter().all(|x| x.is_finite()));
    let ds = robust_wam::data::LeRobotDataset::open(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/datasets/mw-v30-image"
    )))
    .unwrap();
    let tp = common::training_time_policy(&run, DType::F32);
    let mut images = BTreeMap::new();
    for cam in tp.cameras() {
        images.insert(cam.clone(), ds.frames(1, cam, &[5]).unwrap().remove(0));
    }
    let (s, sd) = ds.column_f32(1, "observation.state").unwrap();
    let input = PolicyInput {
        images: images.clone(),
        state: s[5 * sd..6 * sd].to_vec(),
        prompt: ds.episode(1).unwrap().tasks[0].clone(),
        seed: 42,
    };
    let want = tp.infer(&input).unwrap();
    assert_eq!(
        want.actions.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        ours.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        "predict differs from the training-time model"
    );
    // another seed gives other actions; the same seed the same
    let other = tp
        .infer(&PolicyInput {
            seed: 7,
            ..input.clone()
        })
        .unwrap();
    assert_ne!(other.actions, want.actions);
    assert_eq!(tp.infer(&input).unwrap().actions, want.actions);

    // given-input mode: PNGs + state + prompt give the same chunk as the dataset frame
    let mut args = vec!["--checkpoint".to_string(), ex.display().to_string()];
    for (cam, img) in &images {
        let p = tmp.path().join(format!("{cam}.png"));
        img.save(&p).unwrap();
        args.push("--image".into());
        args.push(format!("{cam}={}", p.display()));
    }
    let state: Vec<String> = input.state.iter().map(|v| format!("{v:e}")).collect();
    args.extend([
        "--state".into(),
        state.join(","),
        "--prompt".into(),
        input.prompt.clone(),
    ]);
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    let given = predict_json(&a, &tmp.path().join("g.json"));
    assert_eq!(actions(&given), ours);

    // bad observations are named
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&ex)
        .args(["--image", "observation.images.corner=/nonexistent.png"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("/nonexistent.png"), "{e}");
    let mut bad = input.clone();
    bad.state.pop();
    let e = tp.infer(&bad).err().unwrap().to_string();
    assert!(e.contains("17 values") && e.contains("expects 18"), "{e}");
    let mut bad = input.clone();
    bad.images.remove("observation.images.gripper");
    let e = tp.infer(&bad).err().unwrap().to_string();
    assert!(e.contains("observation.images.gripper"), "{e}");
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&ex)
        .args(["--dataset", "tests/fixtures/datasets/mw-v30-image"])
        .args(["--episode", "1", "--frame", "100000"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--frame 100000"));

    // baseline run → a plain WAM checkpoint, still a policy
    let brun = tmp.path().join("brun");
    finetune(
        &tg,
        &brun,
        "baseline",
        &[
            "--set",
            "train.eval_every=1",
            "--set",
            "train.eval_samples=3",
        ],
    );
    // evaluation lines: the sampled chunks of 3 fixed windows vs the dataset's actions
    let evals: Vec<serde_json::Value> = std::fs::read_to_string(brun.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["kind"] == "eval")
        .collect();
    assert_eq!(evals.len(), 2, "{evals:?}");
    for e in &evals {
        let m = e["eval_action_mse"].as_f64().unwrap();
        assert!(m.is_finite() && m > 0.0, "{e}");
        assert!(e["eval_action_mse_first"].as_f64().unwrap().is_finite());
    }
    let bex = tmp.path().join("bexport");
    let log = export(&brun, &bex, &["--reference-pt"]);
    assert!(log.contains("plain WAM checkpoint"), "{log}");
    // the reference's payload holds exactly the export's WAM tensors
    let mcfg = robust_wam::policy::read_model_config(&bex.join("model_config.yaml")).unwrap();
    let pt = FastWam::load(&mcfg, &bex.join("fastwam.pt"), &Device::Cpu, DType::F32).unwrap();
    let st: BTreeMap<String, Tensor> =
        candle_core::safetensors::load(bex.join("model.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .collect();
    let sd = pt.state_dict();
    assert_eq!(sd.len(), st.len());
    for (k, v) in &st {
        let a = v.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = sd[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, b, "{k}");
    }
    assert!(!bex.join("robust_wam.json").exists());
    let bk = candle_core::safetensors::load(bex.join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(!bk.keys().any(|k| k.starts_with("robust_wam.")));
    let bp = predict_json(
        &[
            "--checkpoint",
            bex.to_str().unwrap(),
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
        ],
        &tmp.path().join("b.json"),
    );
    assert_eq!(bp["num_queries"], 0);

    // a base model from a finetune config (random init here: checkpoint null)
    let cp = predict_json(
        &["--config", "configs/robust_tiny.yaml", "--frame", "3"],
        &tmp.path().join("c.json"),
    );
    assert_eq!(actions(&cp).len(), 32);
}

#[test]
fn predict_refuses_a_directory_that_is_not_an_export() {
    let tmp = tempfile::tempdir().unwrap();
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("policy.json") && e.contains("robust-wam export"),
        "{e}"
    );
}

/// `Wan2.2_VAE.pth` is a plain torch state dict without the `model.` prefix: written here with our
/// torch.save writer from the fixture's VAE tensors, it loads and encodes like the safetensors.
#[test]
fn vae_loads_from_a_torch_state_dict() {
    use robust_wam::torch_pt::{random_serialization_id, torch_save_bytes, PtTensor};
    use robust_wam::wam::fastwam::vae::VaeConfig;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fastwam");
    let st = dir.join("vae_encode.safetensors");
    let cfg = VaeConfig {
        dim: 8,
        z_dim: 48,
        dim_mult: vec![1, 2, 4, 4],
        num_res_blocks: 2,
        temperal_downsample: vec![false, true, true],
    };
    let all = candle_core::safetensors::load(&st, &Device::Cpu).unwrap();
    let pts: Vec<(String, PtTensor)> = all
        .iter()
        .filter_map(|(k, t)| {
            k.strip_prefix("model.")
                .map(|k| (k.to_string(), PtTensor::from_tensor(t).unwrap()))
        })
        .collect();
    let refs: Vec<(&str, &PtTensor)> = pts.iter().map(|(k, t)| (k.as_str(), t)).collect();
    let bytes = torch_save_bytes(&refs, "archive", &random_serialization_id()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let pth = tmp.path().join("Wan2.2_VAE.pth");
    std::fs::write(&pth, bytes).unwrap();
    let a = robust_wam::policy::load_vae(&st, &cfg, &Device::Cpu).unwrap();
    let b = robust_wam::policy::load_vae(&pth, &cfg, &Device::Cpu).unwrap();
    let x = robust_wam::policy::seeded_noise(1, (1, 1, 3 * 5 * 32 * 32), &Device::Cpu)
        .unwrap()
        .reshape((1, 3, 5, 32, 32))
        .unwrap();
    let (ya, yb) = (a.encode(&x).unwrap().latents, b.encode(&x).unwrap().latents);
    let d = (ya - yb)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap();
    assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
    // a file of another kind is named
    let bad = tmp.path().join("vae.bin.txt");
    std::fs::write(&bad, "x").unwrap();
    let e = robust_wam::policy::load_vae(&bad, &cfg, &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("vae.bin.txt") && e.contains(".pth"), "{e}");
}
