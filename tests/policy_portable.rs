//! Shareable policies: an export is self-contained (no absolute paths in policy.json, the VAE
//! inside it, files 0644, a model card README.md and a config.json) and predicts the identical
//! chunk (bit-equal) after being copied to another path with the original deleted; `predict`
//! takes a training checkpoint (`RUN/checkpoints/last`) or the run directory directly (exported
//! in memory) with the same result; `export --push-to-hub` is refused before writing anything;
//! `finetune --print-config` and `--version`.

use std::path::Path;

use common::{bin, extract_tiny_targets, finetune_tiny, ok};

mod common;

fn predict(ck: &Path, out: &Path) -> Vec<u32> {
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(ck)
        .args([
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--episode",
            "1",
            "--frame",
            "4",
            "--out",
        ])
        .arg(out)
        .output()
        .unwrap();
    ok(&o, "predict");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().clone())
        .map(|x| (x.as_f64().unwrap() as f32).to_bits())
        .collect()
}

/// Every string value anywhere in a JSON value.
fn strings(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::String(s) => out.push(s.clone()),
        serde_json::Value::Array(a) => a.iter().for_each(|x| strings(x, out)),
        serde_json::Value::Object(o) => o.values().for_each(|x| strings(x, out)),
        _ => {}
    }
}

#[test]
fn an_export_is_portable_and_a_checkpoint_is_a_policy() {
    let tmp = tempfile::tempdir().unwrap();
    let tg = tmp.path().join("targets");
    extract_tiny_targets(&tg);
    let run = tmp.path().join("run");
    let o = finetune_tiny(
        &[
            format!("data.targets={}", tg.display()),
            "train.steps=2".into(),
            "train.save_every=2".into(),
        ],
        &["--out", run.to_str().unwrap()],
    );
    ok(&o, "finetune --out");

    // --push-to-hub runs the Hugging Face CLI on the finished export; without one on PATH it is
    // refused before anything is written
    let ex = tmp.path().join("a/export");
    let push = |out: &Path, path: &Path, id: &str| {
        bin()
            .args(["export", "--checkpoint"])
            .arg(&run)
            .arg("--out")
            .arg(out)
            .args(["--push-to-hub", id])
            .env("PATH", path)
            .env_remove("HF_HUB_OFFLINE")
            .output()
            .unwrap()
    };
    let empty = tmp.path().join("empty-bin");
    std::fs::create_dir_all(&empty).unwrap();
    let o = push(&ex, &empty, "org/name");
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("neither `hf` nor `huggingface-cli` is on PATH")
            && e.contains("pip install -U huggingface_hub"),
        "{e}"
    );
    assert!(!ex.exists());
    // a fake `hf` records its arguments and what the directory held when it ran
    let fake = tmp.path().join("fake-bin");
    std::fs::create_dir_all(&fake).unwrap();
    let log = tmp.path().join("hf.log");
    let script = format!(
        "#!/bin/sh\nprintf '%s\\n' \"$@\" > {log}\n/bin/ls \"$3\" >> {log}\n[ \"$2\" = org/fail ] && exit 3\nexit 0\n",
        log = log.display()
    );
    let hf = fake.join("hf");
    std::fs::write(&hf, script).unwrap();
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&hf, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let pushed = tmp.path().join("pushed");
    let o = push(&pushed, &fake, "org/name@v1");
    let out = ok(&o, "export --push-to-hub");
    assert!(
        out.contains("pushed ") && out.contains("https://huggingface.co/org/name"),
        "{out}"
    );
    let got = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<&str> = got.lines().collect();
    assert_eq!(
        lines[..8],
        [
            "upload",
            "org/name",
            pushed.to_str().unwrap(),
            ".",
            "--repo-type",
            "model",
            "--revision",
            "v1"
        ],
        "{got}"
    );
    assert_eq!(lines[8], "--commit-message", "{got}");
    for f in [
        "model.safetensors",
        "policy.json",
        "README.md",
        "config.json",
    ] {
        assert!(
            lines[10..].contains(&f),
            "{f} was not in the export at upload: {got}"
        );
    }
    // a failed upload leaves the export complete and names the command to rerun
    let failed = tmp.path().join("failed");
    let o = push(&failed, &fake, "org/fail");
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("the upload failed")
            && e.contains("is complete and verified")
            && e.contains("upload org/fail"),
        "{e}"
    );
    assert!(failed.join("policy.json").is_file());

    // a run directory stands for its last checkpoint
    let o = bin()
        .args(["export", "--checkpoint"])
        .arg(&run)
        .arg("--output-dir")
        .arg(&ex)
        .output()
        .unwrap();
    ok(&o, "export RUN");
    let pj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ex.join("policy.json")).unwrap()).unwrap();
    let mut s = vec![];
    strings(&pj, &mut s);
    let host = tmp.path().to_string_lossy().to_string();
    for v in &s {
        assert!(
            !v.starts_with('/') && !v.contains(&host),
            "policy.json holds a host path: {v}"
        );
    }
    assert_eq!(pj["vae"], "vae.safetensors");
    assert_eq!(pj["dataset"], "mw-v30-image");
    assert!(ex.join("vae.safetensors").is_file());
    let card = std::fs::read_to_string(ex.join("README.md")).unwrap();
    for want in [
        "robust_tiny",
        "K (query tokens) | 8",
        "λ_align | 0.1",
        "mw-v30-image",
        "steps | 2 of 2",
        "loss",
    ] {
        assert!(
            card.contains(want),
            "{want:?} not in the model card:\n{card}"
        );
    }
    let cj: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ex.join("config.json")).unwrap()).unwrap();
    assert_eq!(cj["num_queries"], 8);
    assert_eq!(cj["steps"], 2);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        for e in std::fs::read_dir(&ex).unwrap() {
            let p = e.unwrap().path();
            let m = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
            assert_eq!(m, 0o644, "{} has mode {m:o}", p.display());
        }
    }

    let original = predict(&ex, &tmp.path().join("p0.json"));
    let from_ck = predict(&run.join("checkpoints/last"), &tmp.path().join("p1.json"));
    assert_eq!(
        from_ck, original,
        "the checkpoint predicts another chunk than its export"
    );
    let from_run = predict(&run, &tmp.path().join("p2.json"));
    assert_eq!(from_run, original);

    // copied elsewhere (cp -r), original deleted: the identical chunk
    let moved = tmp.path().join("b/elsewhere/policy");
    std::fs::create_dir_all(moved.parent().unwrap()).unwrap();
    let o = std::process::Command::new("cp")
        .arg("-r")
        .arg(&ex)
        .arg(&moved)
        .output()
        .unwrap();
    assert!(o.status.success());
    std::fs::remove_dir_all(tmp.path().join("a")).unwrap();
    let again = predict(&moved, &tmp.path().join("p3.json"));
    assert_eq!(again, original, "the copied export predicts another chunk");

    // without --dataset the local training dataset is not known by a path any more
    let o = bin()
        .args(["predict", "--checkpoint"])
        .arg(&moved)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("mw-v30-image") && e.contains("--dataset"), "{e}");
}

#[test]
fn print_config_resolves_paths_against_the_config_file() {
    let o = bin()
        .args([
            "finetune",
            "--config",
            "configs/robust_tiny.yaml",
            "--device",
            "cuda:3",
            "--out",
            "elsewhere/run",
            "--set",
            "train.steps=3",
            "--print-config",
        ])
        .output()
        .unwrap();
    let y = ok(&o, "finetune --print-config");
    for want in [
        "config: configs/robust_tiny_model.yaml",
        "vae: tests/fixtures/fastwam/vae_encode.safetensors",
        "dataset: tests/fixtures/datasets/mw-v30-image",
        "output_dir: elsewhere/run",
        "device: cuda:3",
        "steps: 3",
    ] {
        assert!(y.contains(want), "{want:?} not in:\n{y}");
    }
    // from another working directory the same files are named
    let tmp = tempfile::tempdir().unwrap();
    let cfg = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robust_tiny.yaml");
    let o = bin()
        .current_dir(tmp.path())
        .args(["finetune", "--print-config", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let y = ok(&o, "finetune --print-config elsewhere");
    let ds = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/datasets/mw-v30-image");
    assert!(y.contains(&format!("dataset: {}", ds.display())), "{y}");
}

#[test]
fn version_shows_the_git_hash() {
    let o = bin().arg("--version").output().unwrap();
    let v = ok(&o, "--version");
    assert!(
        v.starts_with(&format!("robust-wam {} (git ", env!("CARGO_PKG_VERSION"))),
        "{v}"
    );
}

#[test]
fn finetune_device_errors_name_the_flag_or_the_key() {
    let o = bin()
        .args([
            "finetune",
            "--config",
            "configs/robust_tiny.yaml",
            "--set",
            "robust.ablation=baseline",
            "--device",
            "tpu",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--device \"tpu\""), "{e}");
    let o = bin()
        .args([
            "finetune",
            "--config",
            "configs/robust_tiny.yaml",
            "--set",
            "robust.ablation=baseline",
            "--set",
            "train.device=tpu",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("train.device") && e.contains("--device"), "{e}");
}
