//! Hub ids wherever a path goes, without network: a fake `HF_HOME` laid out like the real
//! cache (`hub/datasets--org--name/{refs/main, snapshots/<rev>/...}`,
//! `hub/models--org--name/...`) and a fake `$HF_LEROBOT_HOME`, offline mode. Datasets (library
//! and `extract-targets --dataset org/name`), weights files (`org/name`, `org/name:file`),
//! revisions, the order of the places searched, local paths winning, and the error hints.

use std::path::{Path, PathBuf};

use robust_wam::hub::{resolve_dataset, resolve_weights_file, HubError, HubOptions};

mod common;

const REV: &str = "89abcdef0123456789abcdef0123456789abcdef";
const REV2: &str = "1111111111111111111111111111111111111111";

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_tree(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// `HF_HOME` with the committed MetaWorld dataset as `org/mw` (main → REV, tag v1 → REV2 with
/// the same files) and the tiny VAE as `org/vae` (`Wan2.2_VAE.pth` absent, `vae.safetensors`
/// present).
fn fake_home() -> tempfile::TempDir {
    let home = tempfile::tempdir().unwrap();
    let ds = root().join("tests/fixtures/datasets/mw-v30-image");
    let repo = home.path().join("hub/datasets--org--mw");
    for (r, name) in [(REV, "main"), (REV2, "v1")] {
        copy_tree(&ds, &repo.join("snapshots").join(r));
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("refs").join(name), r).unwrap();
    }
    let m = home.path().join("hub/models--org--vae");
    std::fs::create_dir_all(m.join("snapshots").join(REV)).unwrap();
    std::fs::create_dir_all(m.join("refs")).unwrap();
    std::fs::write(m.join("refs/main"), REV).unwrap();
    std::fs::copy(
        root().join("tests/fixtures/fastwam/vae_encode.safetensors"),
        m.join("snapshots").join(REV).join("vae.safetensors"),
    )
    .unwrap();
    home
}

fn offline(home: &Path) -> HubOptions {
    HubOptions {
        cache_dir: home.join("hub"),
        offline: true,
        token: None,
        endpoint: None,
        progress: false,
        lerobot_home: home.join("lerobot"),
    }
}

#[test]
fn datasets_resolve_from_the_cache_with_revisions() {
    let home = fake_home();
    let o = offline(home.path());
    let p = resolve_dataset("--dataset", "org/mw", None, &o).unwrap();
    assert!(p.ends_with(format!("snapshots/{REV}")), "{}", p.display());
    let p = resolve_dataset("--dataset", "org/mw@v1", None, &o).unwrap();
    assert!(p.ends_with(format!("snapshots/{REV2}")), "{}", p.display());
    let p = resolve_dataset("--dataset", "org/mw", Some("v1"), &o).unwrap();
    assert!(p.ends_with(format!("snapshots/{REV2}")), "{}", p.display());
    let p = resolve_dataset("--dataset", &format!("org/mw@{REV}"), None, &o).unwrap();
    assert!(p.ends_with(format!("snapshots/{REV}")), "{}", p.display());
    // @rev and --revision must agree
    let e = resolve_dataset("--dataset", "org/mw@v1", Some("main"), &o).unwrap_err();
    assert!(e.to_string().contains("disagrees with --revision"), "{e}");
    robust_wam::data::LeRobotDataset::open(&p).unwrap();
}

#[test]
fn lerobot_home_comes_first_and_local_paths_win() {
    let home = fake_home();
    let o = offline(home.path());
    let lh = home.path().join("lerobot/org/mw");
    copy_tree(&root().join("tests/fixtures/datasets/mw-v30-image"), &lh);
    assert_eq!(
        resolve_dataset("--dataset", "org/mw", None, &o).unwrap(),
        lh
    );
    // an explicit revision skips LeRobot's home (its copy has no revision of record)
    let p = resolve_dataset("--dataset", "org/mw@v1", None, &o).unwrap();
    assert!(p.ends_with(format!("snapshots/{REV2}")), "{}", p.display());
    // a local directory named like a repo id wins
    let cwd_like = home.path().join("org/mw");
    std::fs::create_dir_all(&cwd_like).unwrap();
    let s = cwd_like.to_string_lossy().to_string();
    assert_eq!(
        resolve_dataset("--dataset", &s, None, &o).unwrap(),
        cwd_like
    );
}

#[test]
fn a_missing_dataset_names_every_place_tried_and_the_fix() {
    let home = fake_home();
    let o = offline(home.path());
    let e = resolve_dataset("data.dataset", "lerobot/libero_10", None, &o).unwrap_err();
    assert!(matches!(e, HubError::NotFoundIn { .. }), "{e:?}");
    let s = e.to_string();
    for want in [
        "data.dataset \"lerobot/libero_10\"",
        "a local directory",
        "LeRobot's home",
        "lerobot/lerobot/libero_10",
        "datasets--lerobot--libero_10",
        "HF_HUB_OFFLINE",
    ] {
        assert!(s.contains(want), "{want:?} not in: {s}");
    }
    // a mistyped local path is not sent to the hub
    let e = resolve_dataset("--dataset", "./nope/x", None, &o).unwrap_err();
    assert!(e.to_string().contains("no such directory"), "{e}");
}

#[test]
fn weights_files_resolve_by_id_and_by_id_and_file() {
    let home = fake_home();
    let o = offline(home.path());
    let names = robust_wam::policy::VAE_FILE_NAMES;
    let p = resolve_weights_file("model.vae", "org/vae", names, &o).unwrap();
    assert!(
        p.ends_with(format!("snapshots/{REV}/vae.safetensors")),
        "{}",
        p.display()
    );
    let p = resolve_weights_file("model.vae", "org/vae:vae.safetensors", names, &o).unwrap();
    assert!(p.is_file());
    let e = resolve_weights_file("model.vae", "org/vae:other.pth", names, &o).unwrap_err();
    let s = e.to_string();
    assert!(
        s.contains("other.pth") && s.contains("HF_HUB_OFFLINE"),
        "{s}"
    );
    // a local file wins
    let local = root().join("tests/fixtures/fastwam/vae_encode.safetensors");
    let l = local.to_string_lossy().to_string();
    assert_eq!(
        resolve_weights_file("model.vae", &l, names, &o).unwrap(),
        local
    );
    let e = resolve_weights_file("model.checkpoint", "/no/such.pt", names, &o).unwrap_err();
    assert!(e.to_string().contains("model.checkpoint"), "{e}");
}

/// `extract-targets --dataset org/mw` through the binary, `HF_HOME` pointing at the fake
/// cache and `HF_HUB_OFFLINE=1`: the same targets as from the local directory.
#[test]
fn extract_targets_takes_a_dataset_hub_id() {
    let home = fake_home();
    let tmp = tempfile::tempdir().unwrap();
    let run = |ds: &str, out: &PathBuf| {
        common::bin()
            .env("HF_HOME", home.path())
            .env_remove("HF_HUB_CACHE")
            .env("HF_LEROBOT_HOME", home.path().join("lerobot"))
            .env("HF_HUB_OFFLINE", "1")
            .args([
                "extract-targets",
                "--dataset",
                ds,
                "--teacher",
                "tests/fixtures/dinov3/tiny_a",
                "--frame-stride",
                "8",
                "--progress",
                "none",
                "--output-dir",
            ])
            .arg(out)
            .output()
            .unwrap()
    };
    let a = tmp.path().join("a");
    common::ok(&run("org/mw", &a), "extract-targets org/mw");
    let b = tmp.path().join("b");
    common::ok(
        &run("tests/fixtures/datasets/mw-v30-image", &b),
        "extract-targets local",
    );
    let shards = |d: &Path| {
        let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(d.join("episodes"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
            .map(|p| {
                (
                    p.file_name().unwrap().to_string_lossy().to_string(),
                    std::fs::read(&p).unwrap(),
                )
            })
            .collect();
        v.sort();
        v
    };
    let (sa, sb) = (shards(&a), shards(&b));
    assert!(!sa.is_empty());
    assert_eq!(
        sa, sb,
        "targets from the hub id differ from the local dataset's"
    );
    // not cached: the places tried are named
    let o = run("lerobot/libero_10", &tmp.path().join("c"));
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--dataset")
            && e.contains("datasets--lerobot--libero_10")
            && e.contains("HF_HUB_OFFLINE"),
        "{e}"
    );
}
