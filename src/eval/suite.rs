//! The perturbation suite file (`configs/eval/*.yaml`): a seed, the severity levels and a list
//! of named axes, each a list of [`Perturbation`]s (see `docs/eval.md`, Suite format).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::perturb::{Paraphrases, Perturbation, SEVERITIES};

fn d_severities() -> Vec<u8> {
    SEVERITIES.collect()
}

/// One axis of a suite: its name (a row of the table) and its perturbations (averaged).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    /// The row name (`lighting`, `camera`, ...).
    pub name: String,
    /// The perturbations; the axis' error at a level is their mean.
    pub perturbations: Vec<Perturbation>,
}

/// A perturbation suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suite {
    /// The suite's name (in the report).
    pub name: String,
    /// Seed of the perturbations' random draws and of the sampler noise (`--seed` overrides).
    #[serde(default)]
    pub seed: u64,
    /// Severity levels evaluated (each in 1..=5; `--severities` overrides).
    #[serde(default = "d_severities")]
    pub severities: Vec<u8>,
    /// The axes, in table order.
    pub axes: Vec<Axis>,
}

/// The row name of the unperturbed condition.
pub const IND: &str = "InD";

impl Suite {
    /// Read and check a suite file; paraphrase files are resolved relative to it and read.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("--suite {}: {e}", path.display()))?;
        let mut s: Suite =
            serde_yaml::from_str(&text).map_err(|e| format!("--suite {}: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for a in &mut s.axes {
            for p in &mut a.perturbations {
                if let Perturbation::Paraphrase { file } = p {
                    if file.is_relative() {
                        *file = resolve(base, file);
                    }
                }
            }
        }
        s.validate()
            .map_err(|e| format!("--suite {}: {e}", path.display()))?;
        Ok(s)
    }

    /// Checks: at least one axis, unique names (not `InD`), each with perturbations, valid
    /// severities and parameters, readable paraphrase files.
    pub fn validate(&self) -> Result<(), String> {
        if self.axes.is_empty() {
            return Err("`axes` is empty: list at least one axis".into());
        }
        if self.severities.is_empty() {
            return Err("`severities` is empty: list levels in 1..=5".into());
        }
        if let Some(s) = self.severities.iter().find(|s| !SEVERITIES.contains(s)) {
            return Err(format!("`severities`: level {s} is outside 1..=5"));
        }
        for (i, a) in self.axes.iter().enumerate() {
            if a.name == IND || a.name.is_empty() {
                return Err(format!(
                    "axes[{i}].name `{}` is reserved or empty; choose another name",
                    a.name
                ));
            }
            if !a
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-".contains(c))
            {
                return Err(format!(
                    "axes[{i}].name `{}`: use letters, digits, `_` and `-` (it names files)",
                    a.name
                ));
            }
            if self.axes[..i].iter().any(|b| b.name == a.name) {
                return Err(format!("axes[{i}].name `{}` appears twice", a.name));
            }
            if a.perturbations.is_empty() {
                return Err(format!("axes[{i}] (`{}`) has no perturbations", a.name));
            }
            for (j, p) in a.perturbations.iter().enumerate() {
                let key = format!("axes[{i}].perturbations[{j}]");
                p.validate(&key)?;
                if let Perturbation::Paraphrase { file } = p {
                    Paraphrases::read(file).map_err(|e| format!("{key}.file: {e}"))?;
                }
            }
        }
        Ok(())
    }

    /// Keep only the named axes (`--axes`), in the suite's order; an unknown name is an error
    /// listing the suite's axes.
    pub fn select_axes(&mut self, names: &[String]) -> Result<(), String> {
        for n in names {
            if !self.axes.iter().any(|a| &a.name == n) {
                return Err(format!(
                    "--axes {n}: the suite `{}` has no such axis; its axes: {:?}",
                    self.name,
                    self.axes.iter().map(|a| &a.name).collect::<Vec<_>>()
                ));
            }
        }
        self.axes.retain(|a| names.contains(&a.name));
        Ok(())
    }
}

fn resolve(base: &Path, file: &Path) -> PathBuf {
    let p = base.join(file);
    p.canonicalize().unwrap_or(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_suite_loads_with_every_axis() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let s = Suite::load(&root.join("configs/eval/libero_plus_like.yaml")).unwrap();
        let names: Vec<&str> = s.axes.iter().map(|a| a.name.as_str()).collect();
        assert_eq!(
            names,
            ["lighting", "camera", "sensor_noise", "color", "language"]
        );
        assert_eq!(s.severities, vec![1, 2, 3, 4, 5]);
        let lighting: Vec<String> = s.axes[0].perturbations.iter().map(|p| p.name()).collect();
        assert!(
            lighting.contains(&"colored_light_purple".to_string()),
            "{lighting:?}"
        );
        assert!(
            lighting.contains(&"colored_light_cyan".to_string()),
            "{lighting:?}"
        );
    }

    #[test]
    fn bad_suites_are_refused_naming_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("s.yaml");
        let err = |text: &str| {
            std::fs::write(&f, text).unwrap();
            Suite::load(&f).unwrap_err()
        };
        let e = err("name: x\naxes: [{name: a, perturbations: [{kind: brightnes}]}]\n");
        assert!(e.contains("brightnes") && e.contains("s.yaml"), "{e}");
        let e =
            err("name: x\nseverities: [0, 6]\naxes: [{name: a, perturbations: [{kind: blur}]}]\n");
        assert!(e.contains("level 0"), "{e}");
        let e = err("name: x\naxes: [{name: InD, perturbations: [{kind: blur}]}]\n");
        assert!(e.contains("reserved"), "{e}");
        let e = err(
            "name: x\naxes: [{name: a, perturbations: [{kind: colored_light, color: pink}]}]\n",
        );
        assert!(
            e.contains("axes[0].perturbations[0]") && e.contains("pink"),
            "{e}"
        );
        let e = err(
            "name: x\naxes: [{name: a, perturbations: [{kind: paraphrase, file: nope.yaml}]}]\n",
        );
        assert!(
            e.contains("axes[0].perturbations[0].file") && e.contains("nope.yaml"),
            "{e}"
        );
        let mut s = Suite::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/eval/libero_plus_like.yaml"),
        )
        .unwrap();
        let e = s.select_axes(&["lightning".into()]).unwrap_err();
        assert!(
            e.contains("--axes lightning") && e.contains("\"lighting\""),
            "{e}"
        );
        s.select_axes(&["camera".into()]).unwrap();
        assert_eq!(s.axes.len(), 1);
    }
}
