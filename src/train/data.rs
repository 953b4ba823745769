//! FastWAM training batches from a LeRobot dataset and a targets directory.
//!
//! A sample is a window `(episode, t)`; every frame of every episode is a start. Micro-batch
//! `i` takes the samples `i·B .. (i+1)·B` of an endless stream that visits all windows once per
//! epoch, in an order shuffled by `StdRng(splitmix64(seed ⊕ epoch))` — a pure function of the
//! position, so the data position saved in a checkpoint is just `i`.
//!
//! Per window (FastWAM's recipe, shared/fastwam/ARCHITECTURE.md §11):
//! - pixel frames `t + r·n`, n = 0..L/r (r = `action_video_freq_ratio`), each index past the
//!   episode's last frame clamped to it (the last frame replicated) and flagged in
//!   `image_is_pad`; each camera resized to `image_size` (bilinear, `image::imageops` Triangle —
//!   not antialiased like torchvision's Resize: exact only when no resize is needed), the cameras
//!   concatenated side by side, mapped to [−1, 1] and VAE-encoded (posterior mean);
//! - actions at `t .. t+L−1` and the proprio row at `t`, clamped and flagged the same way,
//!   min/max-normalised with the dataset-wide statistics:
//!   `clamp((x − min)·2/(max − min) − 1, −5, 5)`, or `x − min` where `max − min < 1e−4`;
//!   before normalising, the `delta_action_dims` of padded action steps are set to 0 (the
//!   reference's `delta_action_dim_mask`: a padded *delta* action means "do not move");
//! - text: [`crate::policy::TextContext`] — FastWAM's umT5 cache (`kind: umt5_cache`) or a
//!   deterministic stand-in per task string (`kind: stand_in`, NOT umT5);
//! - targets: `z*_{j,c}` = the stored target of frame `min(t + offset_j, len − 1)` of camera c
//!   (offset_j = j·Δ, or 0 for the current-frame ablation), the same clamp as the frames.
//!
//! Targets stored every `s`-th frame (`extract-targets --frame-stride s`, rows `0, s, 2s, …`):
//! a run with queries then starts windows only at stored frames (`t = 0, s, 2s, …`; the config
//! check makes Δ a multiple of `s`), so every `t + j·Δ` inside the episode has its own stored
//! target; a target frame clamped to the episode's last frame `len − 1` takes the last
//! *stored* frame `⌊(len − 1)/s⌋·s` (at most `s − 1` frames earlier; exact when `s = 1`). The
//! run then sees `≈ 1/s` of the windows per epoch; the baseline (no targets) sees them all.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use super::config::Split;
use super::trainer::{splitmix64, BatchSource};
use super::TrainError;
use crate::data::LeRobotDataset;
pub use crate::policy::text::text_stand_in;
pub use crate::policy::MinMax;
use crate::policy::{frames_to_pixels, TextContext, TextSpec};
use crate::robust::RobustConfig;
use crate::targets::{EpisodeTargets, Targets};
use crate::wam::fastwam::vae::WanVaeEncoder;
use crate::wam::fastwam::{FastWam, FastWamBatch};

fn data_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Data(e.to_string())
}

/// Refuse a column with a NaN or an infinity (it would train on it and write `null` statistics
/// into `policy.json`), naming the first bad value's episode, frame, key and dimension.
pub fn check_finite(
    ds: &LeRobotDataset,
    episode: usize,
    key: &str,
    values: &[f32],
    dim: usize,
) -> Result<(), TrainError> {
    let Some(i) = values.iter().position(|v| !v.is_finite()) else {
        return Ok(());
    };
    let n = values.iter().filter(|v| !v.is_finite()).count();
    let file = ds
        .episode(episode)
        .map(|e| ds.root().join(&e.data_file).display().to_string())
        .unwrap_or_else(|_| ds.root().display().to_string());
    Err(data_err(format!(
        "{file}: episode {episode} frame {} column `{key}`[{}] is {} ({n} non-finite value{} in \
         this episode): fix or drop the episode in the dataset (statistics and training need \
         finite values)",
        i / dim.max(1),
        i % dim.max(1),
        values[i],
        if n == 1 { "" } else { "s" }
    )))
}

/// What the source needs to know.
#[derive(Debug, Clone)]
pub struct SourceSpec {
    /// Samples per micro-batch.
    pub batch_size: usize,
    /// Action horizon L.
    pub horizon: usize,
    /// Actions per video frame.
    pub ratio: usize,
    /// Cameras of the video stream.
    pub video_cameras: Vec<String>,
    /// `[h, w]` per camera.
    pub image_size: [usize; 2],
    /// Action column.
    pub action_key: String,
    /// Proprio column.
    pub state_key: String,
    /// The text context source.
    pub text: TextSpec,
    /// Action dimensions that are deltas: zeroed on padded action steps before normalising.
    pub delta_action_dims: Vec<usize>,
    /// The run's seed.
    pub seed: u64,
}

/// Batches for FastWAM from a LeRobot dataset (+ targets when the run has queries).
pub struct LeRobotSource {
    ds: LeRobotDataset,
    targets: Option<Targets>,
    robust: RobustConfig,
    vae: WanVaeEncoder,
    spec: SourceSpec,
    device: Device,
    windows: Vec<(usize, usize)>,
    heldout: Vec<(usize, usize)>,
    columns: HashMap<usize, (Vec<f32>, Vec<f32>)>,
    target_cache: HashMap<usize, EpisodeTargets>,
    action_dim: usize,
    state_dim: usize,
    action_stats: MinMax,
    state_stats: MinMax,
    text: TextContext,
}

impl LeRobotSource {
    /// Read the action/state columns of every episode (for the statistics) and list the
    /// windows.
    pub fn new(
        ds: LeRobotDataset,
        targets: Option<Targets>,
        robust: RobustConfig,
        vae: WanVaeEncoder,
        spec: SourceSpec,
        device: Device,
    ) -> Result<Self, TrainError> {
        Self::with_split(ds, targets, robust, vae, spec, device, None)
    }

    /// [`Self::new`] with a held-out split: training windows and the statistics come from
    /// `split.train_episodes` only; the windows of `split.eval_episodes` are kept apart for
    /// [`Self::spread_windows`] (the in-training evaluation) and never enter the stream.
    pub fn with_split(
        ds: LeRobotDataset,
        targets: Option<Targets>,
        robust: RobustConfig,
        vae: WanVaeEncoder,
        spec: SourceSpec,
        device: Device,
        split: Option<&Split>,
    ) -> Result<Self, TrainError> {
        let mut heldout = vec![];
        let mut columns = HashMap::new();
        let mut all_a = vec![];
        let mut all_s = vec![];
        let (mut ad, mut sd) = (0, 0);
        let mut windows = vec![];
        // with queries, windows start at frames whose targets are stored (module docs)
        let start_stride = match &targets {
            Some(t) if robust.num_queries() > 0 => t.manifest().provenance.frame_stride.max(1),
            _ => 1,
        };
        for ep in ds.episodes().to_vec() {
            let (a, d) = ds
                .column_f32(ep.index, &spec.action_key)
                .map_err(data_err)?;
            let (s, e) = ds.column_f32(ep.index, &spec.state_key).map_err(data_err)?;
            check_finite(&ds, ep.index, &spec.action_key, &a, d)?;
            check_finite(&ds, ep.index, &spec.state_key, &s, e)?;
            if split.is_some_and(|sp| sp.eval_episodes.contains(&ep.index)) {
                heldout.extend((0..ep.length).step_by(start_stride).map(|t| (ep.index, t)));
                columns.insert(ep.index, (a, s));
                continue;
            }
            ad = d;
            sd = e;
            all_a.extend_from_slice(&a);
            all_s.extend_from_slice(&s);
            columns.insert(ep.index, (a, s));
            windows.extend((0..ep.length).step_by(start_stride).map(|t| (ep.index, t)));
        }
        if windows.is_empty() {
            return Err(data_err(if split.is_some() {
                "data.split leaves no training frames"
            } else {
                "the dataset has no frames"
            }));
        }
        if let Some(&d) = spec.delta_action_dims.iter().find(|&&d| d >= ad) {
            return Err(data_err(format!(
                "data.delta_action_dims: dimension {d} is out of range for the {ad}-d `{}` column",
                spec.action_key
            )));
        }
        let text = TextContext::from_spec(&spec.text, &device).map_err(data_err)?;
        Ok(Self {
            text,
            action_stats: MinMax::of(&all_a, ad),
            state_stats: MinMax::of(&all_s, sd),
            ds,
            targets,
            robust,
            vae,
            spec,
            device,
            windows,
            columns,
            heldout,
            target_cache: HashMap::new(),
            action_dim: ad,
            state_dim: sd,
        })
    }

    /// Normalise with these statistics instead of the ones computed from the dataset (the base
    /// checkpoint's own, `data.stats`). Their widths must be the dataset's.
    pub fn set_stats(&mut self, action: MinMax, state: MinMax) -> Result<(), TrainError> {
        if action.dim() != self.action_dim || state.dim() != self.state_dim {
            return Err(data_err(format!(
                "data.stats: {} action and {} state dimensions, the dataset has {} and {}",
                action.dim(),
                state.dim(),
                self.action_dim,
                self.state_dim
            )));
        }
        self.action_stats = action;
        self.state_stats = state;
        Ok(())
    }

    /// The action statistics (saved with the run for inference, `policy.json`).
    pub fn action_stats(&self) -> &MinMax {
        &self.action_stats
    }

    /// The proprio statistics.
    pub fn state_stats(&self) -> &MinMax {
        &self.state_stats
    }

    /// The number of windows (samples per epoch): every frame of every episode, or every
    /// `s`-th with targets stored at frame stride `s`.
    pub fn num_windows(&self) -> usize {
        self.windows.len()
    }

    /// The window of global sample `n`.
    pub fn window(&self, n: u64) -> (usize, usize) {
        let len = self.windows.len() as u64;
        let (epoch, pos) = (n / len, (n % len) as usize);
        let mut order: Vec<usize> = (0..self.windows.len()).collect();
        order.shuffle(&mut StdRng::seed_from_u64(splitmix64(
            self.spec.seed ^ epoch,
        )));
        self.windows[order[pos]]
    }

    fn pixels(&self, ep: usize, t: usize, len: usize) -> Result<(Tensor, Vec<u8>), TrainError> {
        let n = self.spec.horizon / self.spec.ratio + 1;
        let idx: Vec<usize> = (0..n).map(|i| t + i * self.spec.ratio).collect();
        let pad: Vec<u8> = idx.iter().map(|&i| u8::from(i >= len)).collect();
        let idx: Vec<usize> = idx.iter().map(|&i| i.min(len - 1)).collect();
        let [h, w] = self.spec.image_size;
        let c = self.spec.video_cameras.len();
        let mut frames = vec![Vec::with_capacity(c); n]; // [n][C]
        for cam in &self.spec.video_cameras {
            let imgs = self.ds.frames(ep, cam, &idx).map_err(data_err)?;
            for (fi, img) in imgs.into_iter().enumerate() {
                frames[fi].push(img);
            }
        }
        let buf = frames_to_pixels(&frames, self.spec.image_size);
        Ok((Tensor::from_vec(buf, (3, n, h, w * c), &self.device)?, pad))
    }

    fn targets_of(&mut self, ep: usize, t: usize, len: usize) -> Result<Tensor, TrainError> {
        let tg = self
            .targets
            .as_ref()
            .ok_or_else(|| data_err("the run has queries but no targets directory"))?;
        if let std::collections::hash_map::Entry::Vacant(slot) = self.target_cache.entry(ep) {
            slot.insert(tg.episode(ep, &Device::Cpu).map_err(data_err)?);
        }
        let cams = &tg.manifest().provenance.cameras;
        let stride = tg.manifest().provenance.frame_stride.max(1);
        let e = &self.target_cache[&ep];
        let mut rows = vec![];
        for off in self.robust.target_offsets() {
            // past the episode: its last stored frame (module docs)
            let frame = (t + off).min(len - 1) / stride * stride;
            let r = e
                .frame_index
                .iter()
                .position(|&f| f == frame)
                .ok_or_else(|| {
                    data_err(format!(
                    "episode {ep}: no stored target for frame {frame} (targets frame stride {})",
                    tg.manifest().provenance.frame_stride
                ))
                })?;
            for c in &self.robust.cameras {
                let ci = cams.iter().position(|x| x == c).ok_or_else(|| {
                    data_err(format!("camera `{c}` is not in the targets ({cams:?})"))
                })?;
                rows.push(e.targets.get(r)?.get(ci)?); // [d_z]
            }
        }
        Ok(Tensor::stack(&rows, 0)?.to_device(&self.device)?) // [K, d_z]
    }
}

impl BatchSource<FastWam> for LeRobotSource {
    fn get(&mut self, index: u64) -> Result<(FastWamBatch, Option<Tensor>), TrainError> {
        let b = self.spec.batch_size as u64;
        let windows: Vec<(usize, usize)> = (0..b).map(|s| self.window(index * b + s)).collect();
        self.batch_of(&windows)
    }
}

impl LeRobotSource {
    /// `n` windows spread evenly over the held-out episodes when the run has a split, over
    /// the training windows otherwise (the fixed evaluation set), in order.
    pub fn spread_windows(&self, n: usize) -> Vec<(usize, usize)> {
        let w = if self.heldout.is_empty() {
            &self.windows
        } else {
            &self.heldout
        };
        let len = w.len();
        let n = n.clamp(1, len);
        (0..n).map(|i| w[i * len / n]).collect()
    }

    /// Every training window `(episode, t)` (the stream visits each once per epoch).
    pub fn train_windows(&self) -> &[(usize, usize)] {
        &self.windows
    }

    /// The held-out windows (empty without a split).
    pub fn heldout_windows(&self) -> &[(usize, usize)] {
        &self.heldout
    }

    /// The batch (and targets `[B, K, d_z]` when the run has queries) of the given
    /// `(episode, t)` windows.
    pub fn batch_of(
        &mut self,
        windows: &[(usize, usize)],
    ) -> Result<(FastWamBatch, Option<Tensor>), TrainError> {
        let b = windows.len();
        let l = self.spec.horizon;
        let (mut videos, mut ipad, mut acts, mut apad, mut props, mut ctx, mut tgts) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for &(ep, t) in windows {
            let info = self.ds.episode(ep).map_err(data_err)?.clone();
            let len = info.length;
            let (v, p) = self.pixels(ep, t, len)?;
            videos.push(v);
            ipad.extend(p);
            let (a, st) = &self.columns[&ep];
            for i in 0..l {
                let f = (t + i).min(len - 1);
                let padded = t + i >= len;
                apad.push(u8::from(padded));
                for d in 0..self.action_dim {
                    let x = if padded && self.spec.delta_action_dims.contains(&d) {
                        0.0
                    } else {
                        a[f * self.action_dim + d]
                    };
                    acts.push(self.action_stats.normalize(x, d));
                }
                for d in 0..self.state_dim {
                    props.push(self.state_stats.normalize(st[f * self.state_dim + d], d));
                }
            }
            let task = info.tasks.first().cloned().unwrap_or_default();
            ctx.push(
                self.text
                    .context(&task)
                    .map_err(|e| data_err(format!("episode {ep} (task {task:?}): {e}")))?,
            );
            if self.robust.num_queries() > 0 {
                tgts.push(self.targets_of(ep, t, len)?);
            }
        }
        let dev = &self.device;
        let text_len = self.spec.text.context_len();
        let video = Tensor::stack(&videos, 0)?; // [B, 3, T, H, W·C]
        let latents = self.vae.encode(&video)?.latents; // [B, z, F, h, w]
        let n_pix = l / self.spec.ratio + 1;
        let batch = FastWamBatch {
            clean_latents: latents,
            action: Tensor::from_vec(acts, (b, l, self.action_dim), dev)?,
            context: Tensor::stack(&ctx, 0)?, // [B, text_len, text_dim]
            context_mask: Tensor::ones((b, text_len), DType::U8, dev)?,
            proprio: Tensor::from_vec(props, (b, l, self.state_dim), dev)?,
            image_is_pad: Some(Tensor::from_vec(ipad, (b, n_pix), dev)?),
            action_is_pad: Some(Tensor::from_vec(apad, (b, l), dev)?),
        };
        let targets = if tgts.is_empty() {
            None
        } else {
            Some(Tensor::stack(&tgts, 0)?) // [B, K, d_z]
        };
        Ok((batch, targets))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::config::SplitConfig;

    /// With a split, no window of the training stream (two epochs) is in a held-out episode,
    /// every training episode is visited, and the in-training evaluation uses held-out windows.
    #[test]
    fn training_windows_never_come_from_eval_episodes() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let ds = LeRobotDataset::open(&root.join("tests/fixtures/datasets/mw-v30-image")).unwrap();
        let eps: Vec<usize> = ds.episodes().iter().map(|e| e.index).collect();
        let split = SplitConfig {
            eval_episodes: Some(vec![2, 5]),
            eval_fraction: None,
            seed: 0,
        }
        .resolve(&eps)
        .unwrap();
        let cfg = crate::train::config::FinetuneConfig::from_yaml(
            include_str!("../../configs/robust_tiny.yaml"),
            &["robust.ablation=baseline".into()],
            "robust_tiny.yaml",
        )
        .unwrap();
        let vae = crate::policy::load_vae(
            &root.join("tests/fixtures/fastwam/vae_encode.safetensors"),
            cfg.model.vae_config.as_ref().unwrap(),
            &Device::Cpu,
        )
        .unwrap();
        let spec = SourceSpec {
            batch_size: 2,
            horizon: 8,
            ratio: 1,
            video_cameras: cfg.data.video_cameras.clone(),
            image_size: [64, 64],
            action_key: "action".into(),
            state_key: "observation.state".into(),
            text: TextSpec::StandIn {
                context_len: 8,
                dim: 32,
            },
            delta_action_dims: vec![],
            seed: 0,
        };
        let src = LeRobotSource::with_split(
            ds,
            None,
            cfg.robust.clone(),
            vae,
            spec,
            Device::Cpu,
            Some(&split),
        )
        .unwrap();
        let n = src.num_windows() as u64;
        let seen: std::collections::BTreeSet<usize> = (0..2 * n).map(|i| src.window(i).0).collect();
        assert!(!seen.contains(&2) && !seen.contains(&5), "{seen:?}");
        assert_eq!(seen.into_iter().collect::<Vec<_>>(), split.train_episodes);
        assert!(src.heldout_windows().iter().all(|w| [2, 5].contains(&w.0)));
        assert!(src.spread_windows(4).iter().all(|w| [2, 5].contains(&w.0)));
    }
}
