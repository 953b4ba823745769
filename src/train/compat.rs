//! `finetune --resume` compatibility: the config a run is resumed with is compared, key by key,
//! with the run's own `config.yaml`. A key that changes the math (model, data — targets teacher
//! included —, Robust-WAM settings, optimiser, batch size, accumulation, seed) must be equal; a
//! few keys that change only the length or the bookkeeping of the run may change when named in
//! `--allow-config-change`; the rest (the run's name, the prefetch depth, the output dir itself)
//! are not compared.

use std::collections::BTreeMap;
use std::path::Path;

use super::config::FinetuneConfig;

/// Keys a resumed run may change with `--allow-config-change KEY` (they change the run's
/// length, what is logged or saved, or where it runs, not the steps already taken).
pub const SAFE_KEYS: &[&str] = &[
    "train.steps",
    "train.log_every",
    "train.save_every",
    "train.eval_every",
    "train.eval_samples",
    "train.device",
];

/// Keys never compared: cosmetic, or without effect on any number.
pub const IGNORED_KEYS: &[&str] = &[
    "name",
    "data.prefetch",
    "train.output_dir",
    "train.tensorboard",
    "train.loss_curve_log_y",
];

/// Keys holding paths: equal when they name the same file (compared made absolute).
const PATH_KEYS: &[&str] = &[
    "model.config",
    "model.checkpoint",
    "model.vae",
    "data.dataset",
    "data.targets",
    "data.text.dir",
    "data.stats",
];

/// One key whose value differs between the run's config and the new one.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigChange {
    /// The dotted key.
    pub key: String,
    /// The run's value (YAML, one line).
    pub was: String,
    /// The new value.
    pub now: String,
    /// Whether `--allow-config-change` may allow it ([`SAFE_KEYS`]).
    pub safe: bool,
}

fn leaves(prefix: &str, v: &serde_yaml::Value, out: &mut BTreeMap<String, serde_yaml::Value>) {
    match v {
        serde_yaml::Value::Mapping(m) => {
            for (k, x) in m {
                let k = k.as_str().map_or_else(|| format!("{k:?}"), str::to_string);
                let key = if prefix.is_empty() {
                    k
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(&key, x, out);
            }
        }
        serde_yaml::Value::Tagged(t) => leaves(prefix, &t.value, out),
        other => {
            out.insert(prefix.to_string(), other.clone());
        }
    }
}

/// `path` made absolute (canonical when it exists).
fn absolute(path: &Path) -> std::path::PathBuf {
    path.canonicalize().unwrap_or_else(|_| {
        std::env::current_dir()
            .map(|d| d.join(path))
            .unwrap_or_else(|_| path.to_path_buf())
    })
}

fn one_line(v: Option<&serde_yaml::Value>) -> String {
    match v {
        None => "(absent)".into(),
        Some(v) => serde_json::to_string(v).unwrap_or_else(|_| format!("{v:?}")),
    }
}

/// Every compared key whose value differs between `run` (the run's saved config) and `now`.
pub fn changes(run: &FinetuneConfig, now: &FinetuneConfig) -> Vec<ConfigChange> {
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    leaves(
        "",
        &serde_yaml::to_value(run).expect("config serialises"),
        &mut a,
    );
    leaves(
        "",
        &serde_yaml::to_value(now).expect("config serialises"),
        &mut b,
    );
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let mut out = vec![];
    for k in keys {
        if IGNORED_KEYS.contains(&k.as_str()) {
            continue;
        }
        let (x, y) = (a.get(k), b.get(k));
        // a run from before the teacher was recorded: nothing to compare with
        if k == "data.teacher_sha256" && x.is_none_or(serde_yaml::Value::is_null) {
            continue;
        }
        let same = if PATH_KEYS.contains(&k.as_str()) {
            let abs = |v: Option<&serde_yaml::Value>| {
                v.and_then(serde_yaml::Value::as_str)
                    .map(|s| absolute(Path::new(s)))
            };
            abs(x) == abs(y) && x.is_some() == y.is_some()
        } else {
            x == y
        };
        if !same {
            out.push(ConfigChange {
                key: k.clone(),
                was: one_line(x),
                now: one_line(y),
                safe: SAFE_KEYS.contains(&k.as_str()),
            });
        }
    }
    out
}

/// Check a resume: `Ok(changes)` (all safe and allowed) or the refusal message naming every
/// differing key and the fix. `allowed` are the `--allow-config-change` keys; a key outside
/// [`SAFE_KEYS`] there is an error of its own.
pub fn check(
    run: &FinetuneConfig,
    now: &FinetuneConfig,
    allowed: &[String],
    run_config: &Path,
) -> Result<Vec<ConfigChange>, String> {
    for a in allowed {
        if !SAFE_KEYS.contains(&a.as_str()) {
            return Err(format!(
                "--allow-config-change {a}: only {SAFE_KEYS:?} may change on resume; any other \
                 key changes the steps already taken, so start a new run for it (another \
                 train.output_dir)"
            ));
        }
    }
    let ch = changes(run, now);
    let refused: Vec<&ConfigChange> = ch
        .iter()
        .filter(|c| !(c.safe && allowed.contains(&c.key)))
        .collect();
    if refused.is_empty() {
        return Ok(ch);
    }
    let mut msg = format!(
        "cannot resume: the config differs from the run's own ({}) in {} key{}:\n",
        run_config.display(),
        refused.len(),
        if refused.len() == 1 { "" } else { "s" }
    );
    for c in &refused {
        msg.push_str(&format!("  {}: run {}, now {}", c.key, c.was, c.now));
        if c.safe {
            msg.push_str(&format!(" (allowed with --allow-config-change {})", c.key));
        }
        msg.push('\n');
    }
    let unsafe_ = refused.iter().any(|c| !c.safe);
    if unsafe_ {
        msg.push_str(&format!(
            "these change the math of the steps already taken; resume with the run's own config \
             (--config {}), or train the new config as a new run (another train.output_dir). \
             Nothing was changed",
            run_config.display()
        ));
    } else {
        let keys: Vec<&str> = refused.iter().map(|c| c.key.as_str()).collect();
        msg.push_str(&format!(
            "to change {}, pass --allow-config-change {} (see docs/finetune.md). Nothing was \
             changed",
            if keys.len() == 1 { "it" } else { "them" },
            keys.join(" --allow-config-change ")
        ));
    }
    Err(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// configs/robust_tiny.yaml as `finetune` reads it (its paths resolved against configs/).
    fn tiny(over: &[&str]) -> FinetuneConfig {
        let o: Vec<String> = over.iter().map(|s| s.to_string()).collect();
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/robust_tiny.yaml");
        FinetuneConfig::load(&p, &o).unwrap()
    }

    #[test]
    fn same_config_and_ignored_keys_pass() {
        let a = tiny(&[]);
        let b = tiny(&[
            "name=other",
            "data.prefetch=4",
            "train.output_dir=/elsewhere",
        ]);
        assert!(changes(&a, &b).is_empty());
        assert!(check(&a, &b, &[], Path::new("RUN/config.yaml"))
            .unwrap()
            .is_empty());
        // the same file under another spelling
        let c = tiny(&[&format!(
            "data.dataset={}/./tests/fixtures/datasets/mw-v30-image",
            env!("CARGO_MANIFEST_DIR")
        )]);
        assert!(changes(&a, &c).is_empty());
    }

    #[test]
    fn math_keys_are_refused_with_every_key_listed() {
        let a = tiny(&["data.teacher_sha256=aaa"]);
        let b = tiny(&[
            "optim.lr=1e-3",
            "train.batch_size=4",
            "train.grad_accum=2",
            "robust.lambda_align=0.5",
            "robust.ablation=no_temporal_pe",
            "data.teacher_sha256=abc",
            "train.steps=80",
        ]);
        let e = check(
            &a,
            &b,
            &["train.steps".into()],
            Path::new("RUN/config.yaml"),
        )
        .unwrap_err();
        for k in [
            "optim.lr: run 0.0001, now 0.001",
            "train.batch_size: run 2, now 4",
            "train.grad_accum",
            "robust.lambda_align",
            "robust.ablation",
            "data.teacher_sha256: run \"aaa\", now \"abc\"",
            "--config RUN/config.yaml",
        ] {
            assert!(e.contains(k), "{k} missing in {e}");
        }
        assert!(!e.contains("train.steps"), "{e}");
        assert!(e.contains("in 6 keys"), "{e}");
    }

    #[test]
    fn safe_keys_need_the_flag() {
        let a = tiny(&[]);
        let b = tiny(&["train.steps=80", "train.save_every=5"]);
        let e = check(&a, &b, &[], Path::new("R/config.yaml")).unwrap_err();
        assert!(
            e.contains(
                "train.steps: run 40, now 80 (allowed with --allow-config-change train.steps)"
            ) && e.contains(
                "pass --allow-config-change train.save_every --allow-config-change train.steps"
            ),
            "{e}"
        );
        let ok = check(
            &a,
            &b,
            &["train.steps".into(), "train.save_every".into()],
            Path::new("R/config.yaml"),
        )
        .unwrap();
        assert_eq!(ok.len(), 2);
        let e = check(&a, &b, &["optim.lr".into()], Path::new("R/config.yaml")).unwrap_err();
        assert!(e.contains("--allow-config-change optim.lr: only"), "{e}");
    }
}
