//! The run directory (lerobot's layout):
//!
//! ```text
//! RUN/
//!   config.yaml                  the resolved config, written before training starts
//!   metrics.jsonl                one JSON object per logged step (with its wall-clock `time`)
//!   loss_curve.png               the loss curves, redrawn at each checkpoint
//!   train.log                    everything `finetune` printed, with UTC times (appended on resume)
//!   tensorboard/                 TensorBoard event files (`train.tensorboard: true`)
//!   checkpoints/
//!     000006/
//!       model.safetensors        the WAM's trainable tensors (its own key names) + robust_wam.*
//!       training_state/
//!         optimizer.safetensors  AdamW step, m and v per parameter
//!         state.json             step, seed, RNG scheme, data position, schedule
//!     last -> 000006             symlink to the newest complete checkpoint
//! ```
//!
//! Every file is written atomically; a checkpoint is assembled in `checkpoints/.NNNNNN.partial/`
//! and renamed into place, then `last` is swapped by renaming a new symlink over it. A kill at
//! any point leaves the previous checkpoint and `last` intact.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::optim::AdamW;
use super::TrainError;
use crate::util::atomic_write;

/// How to treat an existing run directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunMode {
    /// The directory must not exist yet (or be empty).
    Fresh,
    /// Continue from `checkpoints/last`.
    Resume,
    /// Delete whatever is there and start again.
    Overwrite,
}

/// What a checkpoint's `training_state/state.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    /// Optimiser steps done.
    pub step: u64,
    /// The run's seed.
    pub seed: u64,
    /// How each micro-batch's RNG is derived (the RNG "state" is a pure function of seed and
    /// position, so nothing else needs saving).
    pub rng: String,
    /// Micro-batches consumed (the data position).
    pub data_position: u64,
    /// Peak learning rate, warm-up steps, total steps, floor ratio.
    pub schedule: (f64, u64, u64, f64),
    /// The WAM family.
    pub family: String,
}

/// A run directory.
#[derive(Debug)]
pub struct RunDir {
    root: PathBuf,
    /// `Overwrite` was asked for: the old directory is removed at the first write, not at
    /// `open`, so a start refused after `open` (a missing VAE, a bad checkpoint) loses nothing.
    overwrite_pending: std::sync::atomic::AtomicBool,
    /// The directory exists (`create` ran).
    created: std::sync::atomic::AtomicBool,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

impl Clone for RunDir {
    fn clone(&self) -> Self {
        use std::sync::atomic::Ordering::SeqCst;
        RunDir {
            root: self.root.clone(),
            overwrite_pending: self.overwrite_pending.load(SeqCst).into(),
            created: self.created.load(SeqCst).into(),
        }
    }
}

impl RunDir {
    /// Open `root` for a run. `Fresh` refuses a non-empty directory; `Resume` needs a
    /// `checkpoints/last`; `Overwrite` replaces the directory. Returns the run dir and, for
    /// `Resume`, the checkpoint to continue from.
    ///
    /// Nothing is created or removed here: the directory is made (and, for `Overwrite`, the
    /// old one removed) by [`RunDir::create`], which the first write calls. So a start refused
    /// between `open` and training leaves no run directory behind and the old run intact.
    pub fn open(root: &Path, mode: RunMode) -> Result<(Self, Option<PathBuf>), TrainError> {
        // an empty `checkpoints/` is what a start refused before training leaves: still empty
        let empty_dir = |d: &Path| fs::read_dir(d).is_ok_and(|mut e| e.next().is_none());
        let non_empty = root.exists()
            && fs::read_dir(root)
                .map_err(io_err(root))?
                .flatten()
                .any(|e| !(e.file_name() == "checkpoints" && empty_dir(&e.path())));
        let run = RunDir {
            root: root.to_path_buf(),
            overwrite_pending: (mode == RunMode::Overwrite).into(),
            created: false.into(),
        };
        let resume_from = match mode {
            RunMode::Fresh if non_empty => {
                return Err(TrainError::Exists(root.display().to_string()));
            }
            RunMode::Resume => Some(run.last_checkpoint().ok_or_else(|| run.why_no_last())?),
            _ => None,
        };
        Ok((run, resume_from))
    }

    /// Make the run directory (`RUN/checkpoints/`), first removing the old one when `open` was
    /// asked to overwrite. Idempotent; every write calls it.
    pub fn create(&self) -> Result<(), TrainError> {
        use std::sync::atomic::Ordering::SeqCst;
        if self.created.load(SeqCst) {
            return Ok(());
        }
        if self.overwrite_pending.swap(false, SeqCst) && self.root.exists() {
            fs::remove_dir_all(&self.root).map_err(io_err(&self.root))?;
        }
        fs::create_dir_all(self.root.join("checkpoints")).map_err(io_err(&self.root))?;
        self.created.store(true, SeqCst);
        // what the command printed so far, and from now on (when it captures: `finetune`)
        let log = self.root.join("train.log");
        crate::util::tee_attach(&log).map_err(io_err(&log))?;
        Ok(())
    }

    /// The run directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `RUN/metrics.jsonl`.
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }

    /// Write the resolved config (`config.yaml`).
    pub fn write_config(&self, yaml: &str) -> Result<(), TrainError> {
        self.create()?;
        let p = self.root.join("config.yaml");
        atomic_write(&p, yaml.as_bytes()).map_err(io_err(&p))
    }

    /// Append one JSON line to `metrics.jsonl`.
    /// An object without a `time` gets one: the wall-clock time of the write, in seconds since
    /// the Unix epoch (as TensorBoard's `wall_time`).
    pub fn append_metrics(&self, line: &serde_json::Value) -> Result<(), TrainError> {
        use std::io::Write;
        self.create()?;
        let mut line = line.clone();
        if let Some(o) = line.as_object_mut() {
            o.entry("time")
                .or_insert_with(|| serde_json::json!(super::tensorboard::unix_time()));
        }
        let p = self.metrics_path();
        let mut f = fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&p)
            .map_err(io_err(&p))?;
        writeln!(f, "{line}").map_err(io_err(&p))
    }

    /// Drop metric lines of steps after `step` (those a killed run logged past its last
    /// checkpoint), so a resumed run's file is one consistent history.
    pub fn truncate_metrics(&self, step: u64) -> Result<(), TrainError> {
        let p = self.metrics_path();
        let Ok(text) = fs::read_to_string(&p) else {
            return Ok(());
        };
        let kept: String = text
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v["step"].as_u64())
                    .is_some_and(|s| s <= step)
            })
            .map(|l| format!("{l}\n"))
            .collect();
        atomic_write(&p, kept.as_bytes()).map_err(io_err(&p))
    }

    /// The metric lines logged so far.
    pub fn read_metrics(&self) -> Vec<serde_json::Value> {
        fs::read_to_string(self.metrics_path())
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// The checkpoint `checkpoints/last` points at, if there is one.
    pub fn last_checkpoint(&self) -> Option<PathBuf> {
        let last = self.root.join("checkpoints").join("last");
        let target = fs::read_link(&last).ok()?;
        let dir = self.root.join("checkpoints").join(target);
        dir.join("model.safetensors").exists().then_some(dir)
    }

    /// Why `checkpoints/last` gives no checkpoint: none was saved yet, or `last` points at a
    /// missing or incomplete directory (then the intact checkpoints are listed).
    fn why_no_last(&self) -> TrainError {
        let ck = self.root.join("checkpoints");
        let last = ck.join("last");
        let Ok(target) = fs::read_link(&last) else {
            if last.exists() {
                return TrainError::Checkpoint(format!(
                    "{} is not a symlink to a checkpoint directory; point it at one: \
                     `ln -sfn NNNNNN {}`",
                    last.display(),
                    last.display()
                ));
            }
            return TrainError::NoCheckpoint(last.display().to_string());
        };
        let mut intact: Vec<String> = fs::read_dir(&ck)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.path().join("model.safetensors").is_file())
            .filter_map(|e| e.file_name().to_str().map(String::from))
            .filter(|n| !n.starts_with('.') && n != "last")
            .collect();
        intact.sort();
        let fix = match intact.last() {
            Some(n) => format!(
                "point it at an intact one: `ln -sfn {n} {}` (checkpoints with weights: {})",
                last.display(),
                intact.join(", ")
            ),
            None => "no checkpoint with weights is left; start again with --overwrite".into(),
        };
        TrainError::Checkpoint(format!(
            "{} points at {}, which is missing or has no model.safetensors; {fix}",
            last.display(),
            target.display()
        ))
    }

    /// Write `checkpoints/<step>/` (model tensors + training state) and point `last` at it.
    pub fn save_checkpoint(
        &self,
        step: u64,
        model: &BTreeMap<String, Tensor>,
        opt: &AdamW,
        state: &TrainingState,
    ) -> Result<PathBuf, TrainError> {
        self.create()?;
        let ck = self.root.join("checkpoints");
        let name = format!("{step:06}");
        let tmp = ck.join(format!(".{name}.partial"));
        if tmp.exists() {
            fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
        }
        fs::create_dir_all(tmp.join("training_state")).map_err(io_err(&tmp))?;
        let mp = tmp.join("model.safetensors");
        crate::util::write_safetensors(&mp, model, None).map_err(io_err(&mp))?;
        opt.save(&tmp.join("training_state/optimizer.safetensors"))?;
        let js = serde_json::to_vec_pretty(state).expect("state serialises");
        let sp = tmp.join("training_state/state.json");
        atomic_write(&sp, &js).map_err(io_err(&sp))?;
        for f in [
            tmp.join("model.safetensors"),
            tmp.join("training_state/optimizer.safetensors"),
        ] {
            fs::File::open(&f)
                .and_then(|f| f.sync_all())
                .map_err(io_err(&f))?;
        }
        let dst = ck.join(&name);
        if dst.exists() {
            fs::remove_dir_all(&dst).map_err(io_err(&dst))?;
        }
        fs::rename(&tmp, &dst).map_err(io_err(&dst))?;
        let link_tmp = ck.join(".last.partial");
        let _ = fs::remove_file(&link_tmp);
        #[cfg(unix)]
        std::os::unix::fs::symlink(&name, &link_tmp).map_err(io_err(&link_tmp))?;
        #[cfg(not(unix))]
        compile_error!("the run directory's `last` pointer needs symlinks (unix)");
        fs::rename(&link_tmp, ck.join("last")).map_err(io_err(&ck))?;
        Ok(dst)
    }
}

/// A checkpoint read back.
pub struct LoadedCheckpoint {
    /// `model.safetensors`.
    pub model: BTreeMap<String, Tensor>,
    /// `training_state/optimizer.safetensors`.
    pub optimizer: HashMap<String, Tensor>,
    /// `training_state/state.json`.
    pub state: TrainingState,
}

/// Read a checkpoint's `training_state/state.json` only.
pub fn read_state(dir: &Path) -> Result<TrainingState, TrainError> {
    let sp = dir.join("training_state/state.json");
    let text = fs::read_to_string(&sp).map_err(io_err(&sp))?;
    serde_json::from_str(&text).map_err(|e| {
        TrainError::Checkpoint(format!(
            "{}: {e} (damaged?); point checkpoints/last at an earlier checkpoint",
            sp.display()
        ))
    })
}

/// Read a checkpoint directory written by [`RunDir::save_checkpoint`].
pub fn load_checkpoint(dir: &Path, device: &Device) -> Result<LoadedCheckpoint, TrainError> {
    let mp = dir.join("model.safetensors");
    let model = candle_core::safetensors::load(&mp, device)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", mp.display())))?
        .into_iter()
        .collect();
    let op = dir.join("training_state/optimizer.safetensors");
    let optimizer = candle_core::safetensors::load(&op, device)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", op.display())))?;
    let state = read_state(dir)?;
    Ok(LoadedCheckpoint {
        model,
        optimizer,
        state,
    })
}
