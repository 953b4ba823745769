//! Offline robustness evaluation (`robust-wam eval`): held-out dataset windows under InD and
//! every (axis, severity) of a perturbation suite, the same perturbed frames and the same
//! sampler noise for every checkpoint; per cell the normalised action MSE of the sampled chunk
//! and of its first step, against the dataset's actions, in each policy's own normalised
//! action space.
//!
//! - [`perturb`]: the image and language perturbations (pure functions, severity 1..=5);
//! - [`suite`]: the suite file;
//! - [`Evaluator`]: one checkpoint's cells, each cached in `OUT/cells/` (resumable).

pub mod perturb;
pub mod suite;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::Tensor;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::commands::predict::{dataset_frame, DatasetFrame};
use crate::data::LeRobotDataset;
use crate::policy::{seeded_noise, Policy, PolicyInput};
use perturb::{perturbation_seed, Paraphrases, Perturbation};
use suite::{Axis, Suite, IND};

/// `n` windows `(episode, frame)` spread evenly over every frame of `episodes` (in order).
pub fn spread_windows(
    ds: &LeRobotDataset,
    episodes: &[usize],
    n: usize,
) -> anyhow::Result<Vec<(usize, usize)>> {
    let mut all = vec![];
    for &e in episodes {
        let ep = ds.episode(e)?;
        all.extend((0..ep.length).map(|t| (e, t)));
    }
    if all.is_empty() {
        bail!("the evaluated episodes {episodes:?} have no frames");
    }
    let n = n.clamp(1, all.len());
    Ok((0..n).map(|i| all[i * all.len() / n]).collect())
}

/// Seed of the sampler noise of one window (the same for every checkpoint and condition).
pub fn window_noise_seed(seed: u64, episode: usize, frame: usize) -> u64 {
    let h = crate::util::sha256_bytes(format!("noise/{seed}/{episode}/{frame}").as_bytes());
    u64::from_str_radix(&h[..16], 16).expect("hex")
}

/// The errors of one perturbation over the windows of a cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerturbationResult {
    /// [`Perturbation::name`] (`none` for InD).
    pub name: String,
    /// Per window: mean squared error over the valid steps and dimensions of the chunk.
    pub mse: Vec<f64>,
    /// Per window: mean squared error of the first action.
    pub first: Vec<f64>,
}

/// One `(checkpoint, axis, severity)` cell, as cached in `OUT/cells/`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// SHA-256 of what the numbers depend on ([`Evaluator::cell_hash`]).
    pub config_hash: String,
    /// The axis (`InD` for the unperturbed condition).
    pub axis: String,
    /// The level (0 for InD).
    pub severity: u8,
    /// One entry per perturbation of the axis.
    pub perturbations: Vec<PerturbationResult>,
}

impl Cell {
    /// Mean over perturbations of the mean over windows: `(mse, first-step error)`.
    pub fn means(&self) -> (f64, f64) {
        let m = |f: fn(&PerturbationResult) -> &Vec<f64>| {
            let v: Vec<f64> = self
                .perturbations
                .iter()
                .map(|p| f(p).iter().sum::<f64>() / f(p).len().max(1) as f64)
                .collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        (m(|p| &p.mse), m(|p| &p.first))
    }
}

/// The cells of one checkpoint.
pub struct Evaluator<'a> {
    /// The policy.
    pub policy: &'a Policy,
    /// SHA-256 of the checkpoint's files (weights, policy.json, robust_wam.json).
    pub checkpoint_sha: String,
    /// The dataset.
    pub ds: &'a LeRobotDataset,
    /// The windows.
    pub windows: &'a [(usize, usize)],
    /// The seed (perturbations and noise).
    pub seed: u64,
    /// Windows per forward pass.
    pub batch_size: usize,
    /// The cell cache directory of this checkpoint.
    pub cells_dir: PathBuf,
    frames: Vec<DatasetFrame>,
}

/// SHA-256 over the files that make a policy directory's numbers.
pub fn checkpoint_sha(dir: &Path) -> anyhow::Result<String> {
    let mut parts = vec![];
    for f in [
        crate::policy::MODEL_WEIGHTS,
        crate::policy::POLICY_JSON,
        crate::policy::MODEL_CONFIG,
        crate::policy::ROBUST_JSON,
    ] {
        let p = dir.join(f);
        if p.exists() {
            parts.push(format!(
                "{f}={}",
                crate::util::sha256_file(&p).with_context(|| p.display().to_string())?
            ));
        }
    }
    Ok(crate::util::sha256_bytes(parts.join("\n").as_bytes()))
}

impl<'a> Evaluator<'a> {
    /// Read the windows' frames for `policy` (its cameras, state and action columns).
    pub fn new(
        policy: &'a Policy,
        checkpoint_sha: String,
        ds: &'a LeRobotDataset,
        windows: &'a [(usize, usize)],
        seed: u64,
        batch_size: usize,
        cells_dir: PathBuf,
    ) -> anyhow::Result<Self> {
        let frames = windows
            .iter()
            .map(|&(e, t)| dataset_frame(policy, ds, e, t))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Self {
            policy,
            checkpoint_sha,
            ds,
            windows,
            seed,
            batch_size: batch_size.max(1),
            cells_dir,
            frames,
        })
    }

    /// What a cell's numbers depend on: the checkpoint's files, the dataset, the windows, the
    /// seed, the sampler steps, the batch size, the axis' perturbations and the level.
    pub fn cell_hash(&self, axis: &str, perts: &[Perturbation], severity: u8) -> String {
        let v = serde_json::json!({
            "version": 1,
            "checkpoint": self.checkpoint_sha,
            "dataset": self.ds.root().display().to_string(),
            "windows": self.windows,
            "seed": self.seed,
            "steps": self.policy.steps(),
            "batch_size": self.batch_size,
            "axis": axis,
            "perturbations": perts,
            "severity": severity,
        });
        crate::util::sha256_bytes(v.to_string().as_bytes())
    }

    fn cell_path(&self, axis: &str, severity: u8) -> PathBuf {
        self.cells_dir.join(format!("{axis}_s{severity}.json"))
    }

    /// The cell from the cache when it is there and matches, computed (and cached atomically)
    /// otherwise; `true` when it was computed.
    pub fn cell(
        &self,
        axis: &str,
        perts: &[Perturbation],
        severity: u8,
    ) -> anyhow::Result<(Cell, bool)> {
        let hash = self.cell_hash(axis, perts, severity);
        let path = self.cell_path(axis, severity);
        if let Ok(text) = std::fs::read_to_string(&path) {
            if let Ok(c) = serde_json::from_str::<Cell>(&text) {
                if c.config_hash == hash {
                    return Ok((c, false));
                }
            }
        }
        let mut results = vec![];
        if perts.is_empty() {
            results.push(self.run(None, severity)?);
        }
        for p in perts {
            results.push(self.run(Some(p), severity)?);
        }
        let cell = Cell {
            config_hash: hash,
            axis: axis.to_string(),
            severity,
            perturbations: results,
        };
        std::fs::create_dir_all(&self.cells_dir)
            .with_context(|| self.cells_dir.display().to_string())?;
        let text = serde_json::to_string_pretty(&cell)?;
        crate::util::atomic_write(&path, text.as_bytes())
            .with_context(|| path.display().to_string())?;
        // the numbers as a later run reads them back (serde_json's float parsing may differ
        // from the computed value in the last bit): a resumed eval reports the same numbers
        Ok((serde_json::from_str(&text)?, true))
    }

    /// The errors of every window under one perturbation (None: InD) at `severity`.
    fn run(&self, p: Option<&Perturbation>, severity: u8) -> anyhow::Result<PerturbationResult> {
        let paraphrases = match p {
            Some(Perturbation::Paraphrase { file }) => {
                Some(Paraphrases::read(file).map_err(anyhow::Error::msg)?)
            }
            _ => None,
        };
        let (l, a) = (self.policy.horizon(), self.policy.action_dim());
        let stats = &self.policy.spec().action_stats;
        let (mut mse, mut first) = (vec![], vec![]);
        let idx: Vec<usize> = (0..self.windows.len()).collect();
        for chunk in idx.chunks(self.batch_size) {
            let mut obs = vec![];
            let mut noise = vec![];
            for &i in chunk {
                let (e, t) = self.windows[i];
                let f = &self.frames[i];
                let mut images = BTreeMap::new();
                for (cam, img) in &f.images {
                    let img = match p {
                        Some(p) if !p.is_language() => {
                            let mut rng = StdRng::seed_from_u64(perturbation_seed(
                                self.seed,
                                e,
                                t,
                                cam,
                                &p.name(),
                            ));
                            p.apply_image(img, severity, &mut rng)
                        }
                        _ => img.clone(),
                    };
                    images.insert(cam.clone(), img);
                }
                let prompt = match &paraphrases {
                    Some(pp) => pp
                        .get(&f.task, severity)
                        .map_err(|m| anyhow::anyhow!("episode {e}: {m}"))?
                        .to_string(),
                    None => f.task.clone(),
                };
                let input = PolicyInput {
                    images,
                    state: f.state.clone(),
                    prompt,
                    seed: 0,
                };
                obs.push(
                    self.policy
                        .observation(&input)
                        .with_context(|| format!("episode {e} frame {t}"))?,
                );
                noise.push(seeded_noise(
                    window_noise_seed(self.seed, e, t),
                    (1, l, self.policy.output_dim()),
                    self.policy.device(),
                )?);
            }
            let noise = Tensor::cat(&noise, 0)?; // [B, L, o]
                                                 // the executed action channels (GE-Act's rows also hold the future state)
            let x = self.policy.sample(&obs, &noise)?.narrow(2, 0, a)?; // [B, L, a]
            let x: Vec<f32> = x
                .to_dtype(candle_core::DType::F32)?
                .flatten_all()?
                .to_vec1()?;
            for (bi, &i) in chunk.iter().enumerate() {
                let f = &self.frames[i];
                let pred = &x[bi * l * a..(bi + 1) * l * a];
                if let Some(j) = pred.iter().position(|v| !v.is_finite()) {
                    bail!(
                        "the model produced a non-finite action ({}) for episode {} frame {}",
                        pred[j],
                        self.windows[i].0,
                        self.windows[i].1
                    );
                }
                let se = |s: usize| -> f64 {
                    (0..a)
                        .map(|d| {
                            let g = stats.normalize(f.actions[s * a + d], d);
                            let diff = f64::from(pred[s * a + d] - g);
                            diff * diff
                        })
                        .sum::<f64>()
                };
                let n = f.valid_steps.max(1);
                mse.push((0..n).map(se).sum::<f64>() / (n * a) as f64);
                first.push(se(0) / a as f64);
            }
        }
        Ok(PerturbationResult {
            name: p.map_or("none".to_string(), Perturbation::name),
            mse,
            first,
        })
    }
}

/// The conditions of a suite in table order: InD (level 0, no perturbation), then every axis
/// at every level.
pub fn conditions(suite: &Suite) -> Vec<(String, Vec<Perturbation>, u8)> {
    let mut v = vec![(IND.to_string(), vec![], 0)];
    for Axis {
        name,
        perturbations,
    } in &suite.axes
    {
        for &s in &suite.severities {
            v.push((name.clone(), perturbations.clone(), s));
        }
    }
    v
}

/// The result of one checkpoint: its name, path and every cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointResult {
    /// The label in the tables (the directory's name, made unique).
    pub label: String,
    /// The policy directory.
    pub path: PathBuf,
    /// [`checkpoint_sha`].
    pub sha256: String,
    /// Queries of the policy (0: baseline).
    pub num_queries: usize,
    /// The cells, InD first.
    pub cells: Vec<Cell>,
}

impl CheckpointResult {
    /// `(mse, first)` of InD.
    pub fn ind(&self) -> (f64, f64) {
        self.cells
            .iter()
            .find(|c| c.axis == IND)
            .map_or((f64::NAN, f64::NAN), Cell::means)
    }

    /// `(mse, first)` of an axis: the mean over its levels.
    pub fn axis(&self, axis: &str) -> (f64, f64) {
        let v: Vec<(f64, f64)> = self
            .cells
            .iter()
            .filter(|c| c.axis == axis)
            .map(Cell::means)
            .collect();
        let n = v.len().max(1) as f64;
        (
            v.iter().map(|x| x.0).sum::<f64>() / n,
            v.iter().map(|x| x.1).sum::<f64>() / n,
        )
    }

    /// `(mse, first)` of an axis at one level.
    pub fn level(&self, axis: &str, severity: u8) -> Option<(f64, f64)> {
        self.cells
            .iter()
            .find(|c| c.axis == axis && c.severity == severity)
            .map(Cell::means)
    }
}

/// `(x − ind)/ind`.
pub fn rel(x: f64, ind: f64) -> f64 {
    (x - ind) / ind
}
