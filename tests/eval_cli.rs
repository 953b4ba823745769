//! `robust-wam eval` end to end on the tiny model: two exports of one baseline run with a
//! held-out split (steps 2 and 4), a small suite (3 axes, levels 1 and 3, 4 windows): the
//! side-by-side table, identical numbers on a second run, resume after a partial run and a
//! lost cell, and refusal of checkpoints that do not fit the dataset.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{bin, ok};

struct Setup {
    root: PathBuf,
    run: PathBuf,
    a: PathBuf,
    b: PathBuf,
    suite: PathBuf,
}

/// One baseline run (no targets needed) holding out episodes 2 and 7, exported at steps 2 and 4.
fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("eval_cli");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let run = root.join("run");
        let sets: Vec<String> = [
            "robust.ablation=baseline".to_string(),
            format!("train.output_dir={}", run.display()),
            "train.steps=4".into(),
            "train.save_every=2".into(),
            "train.log_every=2".into(),
            "data.split={eval_episodes: [2, 7]}".into(),
        ]
        .to_vec();
        let o = common::finetune_tiny(&sets, &["--overwrite"]);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        ok(&o, "finetune");
        assert!(
            err.contains("data.split: 7 training episodes, 2 held out [2, 7]"),
            "{err}"
        );
        let (a, b) = (root.join("step2"), root.join("step4"));
        for (ck, out) in [("000002", &a), ("000004", &b)] {
            let o = bin()
                .args(["export", "--checkpoint"])
                .arg(run.join("checkpoints").join(ck))
                .arg("--out")
                .arg(out)
                .output()
                .unwrap();
            ok(&o, "export");
        }
        let paraphrases =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/eval/paraphrases_metaworld.yaml");
        let suite = root.join("suite.yaml");
        std::fs::write(
            &suite,
            format!(
                "name: tiny\nseed: 3\nseverities: [1, 3]\naxes:\n  - name: lighting\n    \
                 perturbations: [{{kind: brightness}}, {{kind: colored_light, color: purple}}]\n  \
                 - name: sensor_noise\n    perturbations: [{{kind: gaussian_noise}}]\n  \
                 - name: language\n    perturbations: [{{kind: paraphrase, file: {}}}]\n",
                paraphrases.display()
            ),
        )
        .unwrap();
        Setup {
            root,
            run,
            a,
            b,
            suite,
        }
    })
}

fn eval(s: &Setup, cks: &[&Path], out: &Path, extra: &[&str]) -> std::process::Output {
    let mut c = bin();
    c.arg("eval");
    for k in cks {
        c.arg("--checkpoint").arg(k);
    }
    c.arg("--suite")
        .arg(&s.suite)
        .args(["--dataset", "tests/fixtures/datasets/mw-v30-image"])
        .arg("--out")
        .arg(out)
        .args(["--windows", "4", "--progress", "none"])
        .args(extra);
    c.output().unwrap()
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn side_by_side_deterministic_and_resumable() {
    let s = setup();
    let out1 = s.root.join("out1");
    let o = eval(s, &[&s.a, &s.b], &out1, &[]);
    let table = ok(&o, "eval");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    // 1 InD + 3 axes × 2 levels = 7 cells per checkpoint
    assert!(err.contains("cells: 14 computed, 0 from"), "{err}");
    assert!(table.contains("| axis | step2 | step4 |"), "{table}");
    for row in [
        "| InD |",
        "| lighting |",
        "| sensor_noise |",
        "| language |",
        "| mean OOD |",
    ] {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
    let j = json(&out1.join("eval.json"));
    // the held-out split the exports record is the default
    assert_eq!(j["episodes"], serde_json::json!([2, 7]));
    for w in j["windows"].as_array().unwrap() {
        assert!([2, 7].contains(&w[0].as_u64().unwrap()), "{w}");
    }
    let ck = j["checkpoints"].as_array().unwrap();
    let ind = |i: usize| ck[i]["ind"]["mse"].as_f64().unwrap();
    assert!(ind(0).is_finite() && ind(0) > 0.0);
    assert_ne!(ind(0), ind(1), "two checkpoints, two numbers");
    // perturbed inputs change the actions: the language axis differs from InD
    let lang = ck[0]["axes"]["language"]["mse"].as_f64().unwrap();
    assert_ne!(lang, ind(0));
    let csv = std::fs::read_to_string(out1.join("eval.csv")).unwrap();
    assert!(
        csv.starts_with("checkpoint,axis,severity,perturbation,"),
        "{csv}"
    );
    assert!(
        csv.contains("step4,lighting,3,colored_light_purple,4,"),
        "{csv}"
    );
    let md = std::fs::read_to_string(out1.join("eval.md")).unwrap();
    assert!(table.contains(&md), "stdout prints eval.md");
    let png = image::open(out1.join("eval.png")).unwrap();
    assert_eq!((png.width(), png.height()), robust_wam::plot::SIZE);

    // a training checkpoint is evaluated as its export (exported in memory): the same numbers
    let outc = s.root.join("out_ck");
    let ck4 = s.run.join("checkpoints/000004");
    let o = eval(s, &[&ck4], &outc, &["--axes", "sensor_noise"]);
    ok(&o, "eval of a training checkpoint");
    let jc = json(&outc.join("eval.json"));
    let c0 = &jc["checkpoints"][0];
    assert_eq!(c0["label"], "run/checkpoints/000004", "{c0}");
    assert_eq!(c0["ind"], ck[1]["ind"]);
    assert_eq!(c0["axes"]["sensor_noise"], ck[1]["axes"]["sensor_noise"]);

    // a second run from scratch gives the same numbers
    let out2 = s.root.join("out2");
    ok(&eval(s, &[&s.a, &s.b], &out2, &[]), "eval again");
    assert_eq!(json(&out2.join("eval.json")), j);

    // resume: a partial run (one axis, one checkpoint), then the full one computes the rest
    let out3 = s.root.join("out3");
    let o = eval(s, &[&s.a], &out3, &["--axes", "lighting"]);
    ok(&o, "partial eval");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(err.contains("cells: 3 computed, 0 from"), "{err}");
    let o = eval(s, &[&s.a, &s.b], &out3, &[]);
    ok(&o, "resumed eval");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(err.contains("cells: 11 computed, 3 from"), "{err}");
    assert_eq!(json(&out3.join("eval.json")), j);
    // a lost cell (a kill before its rename) and a leftover temp file: only it is redone
    let cells: Vec<PathBuf> = std::fs::read_dir(out3.join("cells"))
        .unwrap()
        .flat_map(|d| std::fs::read_dir(d.unwrap().path()).unwrap())
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(cells.len(), 14);
    let lost = cells
        .iter()
        .find(|p| p.ends_with("sensor_noise_s3.json"))
        .unwrap();
    std::fs::remove_file(lost).unwrap();
    std::fs::write(lost.with_extension("json.partial"), b"{\"trunc").unwrap();
    // a cell of another config (here: its hash edited) is recomputed, not trusted
    let other = cells
        .iter()
        .find(|p| p.ends_with("language_s1.json"))
        .unwrap();
    let text = std::fs::read_to_string(other).unwrap();
    let mut c: serde_json::Value = serde_json::from_str(&text).unwrap();
    c["config_hash"] = "stale".into();
    std::fs::write(other, c.to_string()).unwrap();
    let o = eval(s, &[&s.a, &s.b], &out3, &[]);
    ok(&o, "eval after a lost cell");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(err.contains("cells: 2 computed, 12 from"), "{err}");
    assert_eq!(json(&out3.join("eval.json")), j);
    // another seed is another config: nothing is reused and the numbers change
    let o = eval(
        s,
        &[&s.a],
        &out3,
        &["--seed", "9", "--axes", "sensor_noise"],
    );
    ok(&o, "eval with another seed");
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(err.contains("cells: 3 computed, 0 from"), "{err}");
}

/// Copy an export and edit its policy.json.
fn edited(s: &Setup, name: &str, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let dir = s.root.join(name);
    let _ = std::fs::remove_dir_all(&dir);
    common::copy_dir(&s.a, &dir).unwrap();
    let p = dir.join("policy.json");
    let mut v = json(&p);
    edit(&mut v);
    std::fs::write(&p, v.to_string()).unwrap();
    dir
}

#[test]
fn refuses_checkpoints_that_do_not_fit_the_dataset() {
    let s = setup();
    let out = s.root.join("refused");
    let err_of = |cks: &[&Path], extra: &[&str]| {
        let o = eval(s, cks, &out, extra);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let state = edited(s, "state8", |v| {
        v["state_stats"]["min"] = serde_json::json!(vec![0.0; 8]);
        v["state_stats"]["max"] = serde_json::json!(vec![1.0; 8]);
    });
    let e = err_of(&[&s.a, &state], &[]);
    assert!(
        e.contains("state8")
            && e.contains("state width is 8 (`observation.state`)")
            && e.contains("`observation.state` 18 wide"),
        "{e}"
    );
    let action = edited(s, "action7", |v| {
        v["action_stats"]["min"] = serde_json::json!(vec![0.0; 7]);
        v["action_stats"]["max"] = serde_json::json!(vec![1.0; 7]);
    });
    let e = err_of(&[&action], &[]);
    assert!(
        e.contains("action width is 7") && e.contains("4 wide"),
        "{e}"
    );
    let cam = edited(s, "cam", |v| {
        v["video_cameras"] = serde_json::json!(["observation.images.top"]);
    });
    let e = err_of(&[&cam], &[]);
    assert!(
        e.contains("camera `observation.images.top`") && e.contains("observation.images.corner"),
        "{e}"
    );
    // no recorded split: eval will not guess which episodes were held out
    let nosplit = edited(s, "nosplit", |v| {
        v.as_object_mut().unwrap().remove("split");
    });
    let e = err_of(&[&nosplit], &[]);
    assert!(
        e.contains("no held-out split") && e.contains("--episodes"),
        "{e}"
    );
    let e = err_of(&[&nosplit], &["--episodes", "2,99"]);
    assert!(e.contains("episode 99 is not in the dataset"), "{e}");
    assert!(
        !out.join("eval.json").exists(),
        "nothing written on refusal"
    );
}
