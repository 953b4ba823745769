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
//!   (the reference's `delta_action_dim_mask` zeroing of padded delta dims is not applied yet);
//! - text: a deterministic stand-in per task string — `text_len × text_dim` N(0, 1) values from
//!   `StdRng` seeded by the first 8 bytes of SHA-256 of the task string (NOT umT5);
//! - targets: `z*_{j,c}` = the stored target of frame `min(t + offset_j, len − 1)` of camera c
//!   (offset_j = j·Δ, or 0 for the current-frame ablation), the same clamp as the frames.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;

use super::trainer::{splitmix64, BatchSource};
use super::TrainError;
use crate::data::LeRobotDataset;
use crate::robust::RobustConfig;
use crate::targets::{EpisodeTargets, Targets};
use crate::wam::fastwam::vae::WanVaeEncoder;
use crate::wam::fastwam::{FastWam, FastWamBatch};

fn data_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Data(e.to_string())
}

/// Min/max normalisation statistics of one column.
#[derive(Debug, Clone, PartialEq)]
pub struct MinMax {
    /// Per-dimension minimum.
    pub min: Vec<f32>,
    /// Per-dimension maximum.
    pub max: Vec<f32>,
}

impl MinMax {
    /// Statistics over every row of `values` (`[rows, dim]` row-major).
    pub fn of(values: &[f32], dim: usize) -> Self {
        let mut min = vec![f32::INFINITY; dim];
        let mut max = vec![f32::NEG_INFINITY; dim];
        for row in values.chunks(dim) {
            for (i, &x) in row.iter().enumerate() {
                min[i] = min[i].min(x);
                max[i] = max[i].max(x);
            }
        }
        Self { min, max }
    }

    /// FastWAM's `SingleFieldLinearNormalizer` (mode min/max).
    pub fn normalize(&self, x: f32, i: usize) -> f32 {
        let range = self.max[i] - self.min[i];
        if range < 1e-4 {
            x - self.min[i]
        } else {
            ((x - self.min[i]) * 2.0 / range - 1.0).clamp(-5.0, 5.0)
        }
    }
}

/// The deterministic text stand-in of a task string: `[text_len, text_dim]`.
pub fn text_stand_in(task: &str, text_len: usize, text_dim: usize) -> Vec<f32> {
    let h = crate::util::sha256_bytes(task.as_bytes());
    let seed = u64::from_str_radix(&h[..16], 16).expect("hex");
    let mut rng = StdRng::seed_from_u64(seed);
    (0..text_len * text_dim)
        .map(|_| {
            use rand::Rng;
            let u1: f64 = 1.0 - rng.gen::<f64>();
            let u2: f64 = rng.gen::<f64>();
            ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
        })
        .collect()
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
    /// Text tokens of the stand-in.
    pub text_len: usize,
    /// Text width.
    pub text_dim: usize,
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
    columns: HashMap<usize, (Vec<f32>, Vec<f32>)>,
    target_cache: HashMap<usize, EpisodeTargets>,
    action_dim: usize,
    state_dim: usize,
    action_stats: MinMax,
    state_stats: MinMax,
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
        let mut columns = HashMap::new();
        let mut all_a = vec![];
        let mut all_s = vec![];
        let (mut ad, mut sd) = (0, 0);
        let mut windows = vec![];
        for ep in ds.episodes().to_vec() {
            let (a, d) = ds
                .column_f32(ep.index, &spec.action_key)
                .map_err(data_err)?;
            let (s, e) = ds.column_f32(ep.index, &spec.state_key).map_err(data_err)?;
            ad = d;
            sd = e;
            all_a.extend_from_slice(&a);
            all_s.extend_from_slice(&s);
            columns.insert(ep.index, (a, s));
            windows.extend((0..ep.length).map(|t| (ep.index, t)));
        }
        if windows.is_empty() {
            return Err(data_err("the dataset has no frames"));
        }
        Ok(Self {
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
            target_cache: HashMap::new(),
            action_dim: ad,
            state_dim: sd,
        })
    }

    /// The action statistics (saved with the run for inference).
    pub fn action_stats(&self) -> &MinMax {
        &self.action_stats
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
        let mut buf = vec![0f32; 3 * n * h * w * c];
        for (ci, cam) in self.spec.video_cameras.iter().enumerate() {
            let frames = self.ds.frames(ep, cam, &idx).map_err(data_err)?;
            for (fi, img) in frames.into_iter().enumerate() {
                let img = if img.width() as usize != w || img.height() as usize != h {
                    image::imageops::resize(
                        &img,
                        w as u32,
                        h as u32,
                        image::imageops::FilterType::Triangle,
                    )
                } else {
                    img
                };
                for (x, y, p) in img.enumerate_pixels() {
                    for ch in 0..3 {
                        let o = ((ch * n + fi) * h + y as usize) * (w * c) + ci * w + x as usize;
                        buf[o] = p.0[ch] as f32 / 255.0 * 2.0 - 1.0;
                    }
                }
            }
        }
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
        let e = &self.target_cache[&ep];
        let mut rows = vec![];
        for off in self.robust.target_offsets() {
            let frame = (t + off).min(len - 1);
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
        let b = self.spec.batch_size;
        let l = self.spec.horizon;
        let (mut videos, mut ipad, mut acts, mut apad, mut props, mut ctx, mut tgts) =
            (vec![], vec![], vec![], vec![], vec![], vec![], vec![]);
        for s in 0..b {
            let (ep, t) = self.window(index * b as u64 + s as u64);
            let info = self.ds.episode(ep).map_err(data_err)?.clone();
            let len = info.length;
            let (v, p) = self.pixels(ep, t, len)?;
            videos.push(v);
            ipad.extend(p);
            let (a, st) = &self.columns[&ep];
            for i in 0..l {
                let f = (t + i).min(len - 1);
                apad.push(u8::from(t + i >= len));
                for d in 0..self.action_dim {
                    acts.push(self.action_stats.normalize(a[f * self.action_dim + d], d));
                }
                for d in 0..self.state_dim {
                    props.push(self.state_stats.normalize(st[f * self.state_dim + d], d));
                }
            }
            let task = info.tasks.first().cloned().unwrap_or_default();
            ctx.extend(text_stand_in(&task, self.spec.text_len, self.spec.text_dim));
            if self.robust.num_queries() > 0 {
                tgts.push(self.targets_of(ep, t, len)?);
            }
        }
        let dev = &self.device;
        let video = Tensor::stack(&videos, 0)?; // [B, 3, T, H, W·C]
        let latents = self.vae.encode(&video)?.latents; // [B, z, F, h, w]
        let n_pix = l / self.spec.ratio + 1;
        let batch = FastWamBatch {
            clean_latents: latents,
            action: Tensor::from_vec(acts, (b, l, self.action_dim), dev)?,
            context: Tensor::from_vec(ctx, (b, self.spec.text_len, self.spec.text_dim), dev)?,
            context_mask: Tensor::ones((b, self.spec.text_len), DType::U8, dev)?,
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
