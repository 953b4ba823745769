//! Model file resolution without network: local directories and a fake Hugging Face cache
//! (`models--org--name/{refs/main, snapshots/<rev>/...}`), offline mode.

use std::path::{Path, PathBuf};

use robust_wam::hub::{resolve_model_files_with, HubError, HubOptions, ModelSource};

const REV: &str = "0123456789abcdef0123456789abcdef01234567";

/// A fake HF_HOME with `hub/models--org--tiny/` holding config.json + model.safetensors.
fn fake_hf_home() -> tempfile::TempDir {
    let home = tempfile::tempdir().unwrap();
    let repo = home.path().join("hub/models--org--tiny");
    let snap = repo.join("snapshots").join(REV);
    std::fs::create_dir_all(&snap).unwrap();
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), REV).unwrap();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov3/tiny_a");
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(src.join(f), snap.join(f)).unwrap();
    }
    home
}

fn offline(cache: PathBuf) -> HubOptions {
    HubOptions {
        cache_dir: cache.clone(),
        offline: true,
        token: None,
        endpoint: None,
        progress: false,
        lerobot_home: cache.join("no-lerobot-home"),
    }
}

#[test]
fn offline_cache_resolves_branch_and_commit() {
    let home = fake_hf_home();
    let opts = offline(home.path().join("hub"));
    let files = resolve_model_files_with(
        "org/tiny",
        &["config.json", "model.safetensors"],
        &["preprocessor_config.json"],
        &opts,
    )
    .unwrap();
    assert_eq!(files.id, "org/tiny");
    assert_eq!(
        files.source,
        ModelSource::Hub {
            repo: "org/tiny".into(),
            revision: "main".into(),
            offline: true
        }
    );
    let p = files.get("model.safetensors").unwrap();
    assert!(
        p.ends_with(format!("snapshots/{REV}/model.safetensors")),
        "{}",
        p.display()
    );
    assert!(files.get("preprocessor_config.json").is_none());
    // a commit hash as the revision
    let files =
        resolve_model_files_with(&format!("org/tiny@{REV}"), &["config.json"], &[], &opts).unwrap();
    assert!(files.get("config.json").unwrap().is_file());
}

#[test]
fn offline_missing_file_is_named() {
    let home = fake_hf_home();
    let opts = offline(home.path().join("hub"));
    let e = resolve_model_files_with("org/tiny", &["config.json", "tokenizer.json"], &[], &opts)
        .unwrap_err();
    assert!(matches!(&e, HubError::NotInCache { file, .. } if file == "tokenizer.json"));
    let s = e.to_string();
    assert!(s.contains("tokenizer.json of org/tiny"), "{s}");
    assert!(s.contains("unset HF_HUB_OFFLINE"), "{s}");
    // a repo that is not cached at all
    let e = resolve_model_files_with("org/other", &["config.json"], &[], &opts).unwrap_err();
    assert!(e.to_string().contains("config.json of org/other"), "{e}");
}

#[test]
fn local_dir_lists_every_missing_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("config.json"), "{}").unwrap();
    let e = resolve_model_files_with(
        dir.path().to_str().unwrap(),
        &["config.json", "model.safetensors", "tokenizer.json"],
        &[],
        &offline(dir.path().into()),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("lacks model.safetensors, tokenizer.json"), "{e}");
}

#[test]
fn local_dir_wins_and_optional_files_are_found() {
    let dir = tempfile::tempdir().unwrap();
    for f in [
        "config.json",
        "model.safetensors",
        "preprocessor_config.json",
    ] {
        std::fs::write(dir.path().join(f), "x").unwrap();
    }
    let files = resolve_model_files_with(
        dir.path().to_str().unwrap(),
        &["config.json", "model.safetensors"],
        &["preprocessor_config.json", "absent.json"],
        &offline(dir.path().into()),
    )
    .unwrap();
    assert_eq!(files.source, ModelSource::LocalDir(dir.path().into()));
    assert!(files.get("preprocessor_config.json").is_some());
    assert!(files.get("absent.json").is_none());
}

#[test]
fn not_a_dir_and_not_a_repo_id() {
    let dir = tempfile::tempdir().unwrap();
    let opts = offline(dir.path().into());
    for arg in ["./no/such/dir", "/abs/missing", "a/b/c"] {
        let e = resolve_model_files_with(arg, &["config.json"], &[], &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not an existing directory"), "{arg}: {e}");
    }
    // a file instead of a dir
    let f = dir.path().join("model.safetensors");
    std::fs::write(&f, "x").unwrap();
    let e = resolve_model_files_with(f.to_str().unwrap(), &["config.json"], &[], &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("pass the directory that holds it"), "{e}");
}

#[test]
fn from_env_reads_hf_home_offline_and_token() {
    // The only test in this binary that touches the environment.
    let home = fake_hf_home();
    std::fs::write(home.path().join("token"), "hf_filetoken\n").unwrap();
    std::env::set_var("HF_HOME", home.path());
    std::env::remove_var("HF_HUB_CACHE");
    std::env::remove_var("HF_TOKEN");
    std::env::remove_var("HF_TOKEN_PATH");
    std::env::set_var("HF_HUB_OFFLINE", "1");
    let opts = HubOptions::from_env();
    assert_eq!(opts.cache_dir, home.path().join("hub"));
    assert!(opts.offline);
    assert_eq!(opts.token.as_deref(), Some("hf_filetoken"));
    std::env::set_var("HF_TOKEN", "hf_envtoken");
    assert_eq!(HubOptions::from_env().token.as_deref(), Some("hf_envtoken"));
    let files =
        robust_wam::hub::resolve_model_files("org/tiny", &["model.safetensors"], &[]).unwrap();
    assert!(files.get("model.safetensors").unwrap().is_file());
    // the teacher loads through the same path
    let t = robust_wam::teacher::Teacher::load(
        "org/tiny",
        &candle_core::Device::Cpu,
        candle_core::DType::F32,
    )
    .unwrap();
    assert_eq!(t.id(), "org/tiny");
}
