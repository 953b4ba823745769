//! The reference's normalisation statistics file, `dataset_stats.json`
//! (`BaseLerobotDataset.get_dataset_stats`, written by `save_dataset_stats_to_json` into the
//! reference's run dir and read back through `pretrained_norm_stats`).
//!
//! Layout (tensors as nested lists):
//!
//! ```text
//! { "state":  { "<key>": { "global_min": [d], "global_max": [d], "global_mean": [d],
//!                          "global_std": [d], "global_q01": [d], "global_q99": [d],
//!                          "stepwise_min": [T, d], ... }, ... },
//!   "action": { "<key>": { ... }, ... },
//!   "num_episodes": N, "num_transition": M }
//! ```
//!
//! `<key>` is a `shape_meta` entry (`default` for the whole `action` / `observation.state`
//! column; several keys are the column's parts in order and are concatenated). The LIBERO
//! recipe normalises with mode min/max on the global statistics (`use_stepwise_action_norm:
//! false`), so `global_min` / `global_max` are what is used; the other fields are ignored.

use std::path::Path;

use serde::de::{Deserialize, Deserializer, MapAccess, Visitor};

use crate::policy::MinMax;

/// A JSON object with its keys in file order (the order of the reference's `shape_meta`).
struct Ordered(Vec<(String, serde_json::Value)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Ordered, A::Error> {
                let mut v = vec![];
                while let Some((k, x)) = m.next_entry::<String, serde_json::Value>()? {
                    v.push((k, x));
                }
                Ok(Ordered(v))
            }
        }
        d.deserialize_map(V)
    }
}

#[derive(serde::Deserialize)]
struct File {
    state: Ordered,
    action: Ordered,
}

/// The action and proprio statistics of a reference `dataset_stats.json`, checked against the
/// dataset's widths: `(action, state)`. Errors name the file, the field and the fix.
pub fn read_dataset_stats(
    path: &Path,
    action_dim: usize,
    state_dim: usize,
) -> anyhow::Result<(MinMax, MinMax)> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("data.stats {}: {e}", path.display()))?;
    let f: File = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "data.stats {}: not a FastWAM dataset_stats.json ({e}); expected {{\"state\": {{KEY: \
             {{\"global_min\": [...], \"global_max\": [...]}}}}, \"action\": {{...}}}}",
            path.display()
        )
    })?;
    let action = part(path, "action", &f.action, action_dim)?;
    let state = part(path, "state", &f.state, state_dim)?;
    Ok((action, state))
}

fn part(path: &Path, field: &str, keys: &Ordered, want: usize) -> anyhow::Result<MinMax> {
    let at = |k: &str, s: &str| format!("data.stats {}: {field}.{k}.{s}", path.display());
    if keys.0.is_empty() {
        anyhow::bail!("data.stats {}: `{field}` has no keys", path.display());
    }
    let (mut min, mut max) = (vec![], vec![]);
    for (k, v) in &keys.0 {
        let vec = |s: &str| -> anyhow::Result<Vec<f32>> {
            let a = v
                .get(s)
                .and_then(|x| x.as_array())
                .ok_or_else(|| anyhow::anyhow!("{}: missing (a list of numbers)", at(k, s)))?;
            a.iter()
                .map(|x| {
                    x.as_f64()
                        .map(|x| x as f32)
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| anyhow::anyhow!("{}: {x} is not a finite number", at(k, s)))
                })
                .collect()
        };
        let (lo, hi) = (vec("global_min")?, vec("global_max")?);
        if lo.len() != hi.len() {
            anyhow::bail!(
                "{}: {} values but global_max has {}",
                at(k, "global_min"),
                lo.len(),
                hi.len()
            );
        }
        if let Some(i) = (0..lo.len()).find(|&i| lo[i] > hi[i]) {
            anyhow::bail!(
                "{}: dimension {i} has min {} > max {}",
                at(k, "global_min"),
                lo[i],
                hi[i]
            );
        }
        min.extend(lo);
        max.extend(hi);
    }
    if min.len() != want {
        let names: Vec<&str> = keys.0.iter().map(|(k, _)| k.as_str()).collect();
        anyhow::bail!(
            "data.stats {}: `{field}` ({}) has {} dimensions but the dataset's {field} column has \
             {want}; use the stats file of the checkpoint trained on this dataset's layout, or \
             drop data.stats to compute them from the dataset",
            path.display(),
            names.join(" + "),
            min.len()
        );
    }
    Ok(MinMax {
        min,
        max,
        q01: None,
        q99: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, text: &str) -> std::path::PathBuf {
        let p = dir.join("dataset_stats.json");
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn parts_are_concatenated_in_file_order() {
        let tmp = tempfile::tempdir().unwrap();
        // keys deliberately not in sorted order: "eef" after "gripper" would be wrong
        let p = write(
            tmp.path(),
            r#"{"state": {"default": {"global_min": [0, 1], "global_max": [2, 3],
                 "stepwise_min": [[0, 1]]}},
               "action": {"gripper": {"global_min": [-1], "global_max": [1]},
                          "eef": {"global_min": [-2, -3], "global_max": [2, 3]}},
               "num_episodes": 3, "num_transition": 30}"#,
        );
        let (a, s) = read_dataset_stats(&p, 3, 2).unwrap();
        assert_eq!(a.min, vec![-1.0, -2.0, -3.0]);
        assert_eq!(a.max, vec![1.0, 2.0, 3.0]);
        assert_eq!(s.min, vec![0.0, 1.0]);
        assert_eq!(s.max, vec![2.0, 3.0]);
    }

    #[test]
    fn wrong_widths_and_bad_values_are_named() {
        let tmp = tempfile::tempdir().unwrap();
        let ok = r#"{"state": {"default": {"global_min": [0], "global_max": [1]}},
                     "action": {"default": {"global_min": [0, 0], "global_max": [1, 1]}}}"#;
        let p = write(tmp.path(), ok);
        let e = read_dataset_stats(&p, 4, 1).unwrap_err().to_string();
        assert!(
            e.contains("`action` (default) has 2 dimensions") && e.contains("has 4"),
            "{e}"
        );
        let p = write(tmp.path(), &ok.replace("[1, 1]", "[1, -1]"));
        let e = read_dataset_stats(&p, 2, 1).unwrap_err().to_string();
        assert!(e.contains("action.default.global_min: dimension 1"), "{e}");
        let p = write(
            tmp.path(),
            &ok.replace("\"global_max\": [1]", "\"global_max\": [null]"),
        );
        let e = read_dataset_stats(&p, 2, 1).unwrap_err().to_string();
        assert!(
            e.contains("state.default.global_max: null is not a finite number"),
            "{e}"
        );
        let p = write(tmp.path(), r#"{"action": {}}"#);
        let e = read_dataset_stats(&p, 2, 1).unwrap_err().to_string();
        assert!(e.contains("not a FastWAM dataset_stats.json"), "{e}");
    }
}
