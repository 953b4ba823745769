//! GE-Act's training batches (shared/geact/ARCHITECTURE.md §11, `data/libero_dataset.py`),
//! assembled from the family-free [`LeRobotWindows`]. Per window `(episode, t)`, `t` the
//! current frame:
//! - action rows `k = t+1 … t+T` (clamped to the episode's last frame, no pad flag, as the
//!   reference), each `[a_k ; s_k]` normalised with q01/q99 (`(x − q01)/(q99 − q01 + 1e−6)·2 −
//!   1`), so the model also predicts the future states;
//! - the history token `[0…0 ; s_t]` (zeros in the action channels);
//! - P memory frames: `P − 1` earlier indices drawn from the reference's window `[max(0, t + 1 +
//!   T − sample_n_frames), t)` (sorted; without replacement when there are enough, with
//!   replacement otherwise; `t` itself when the episode has no earlier frame), then `t`. Each
//!   camera is a view; each frame is resized to `image_size`, mapped to [−1, 1] and encoded by
//!   the LTX VAE as its own 1-frame clip; the latent is a posterior **sample** (`get_latents`),
//!   normalised with the VAE's `latents_mean`/`latents_std`. The future clip is not encoded:
//!   its latents are replaced by pure noise in the training step (§8);
//! - text: the T5 states of the task and their mask (`t5_cache`, or the stand-in); with
//!   `caption_dropout_p > 0` the empty caption's states are read too.
//!
//! Not applied: the reference's colour jitter before the VAE (`use_color_jitter`), an
//! augmentation left to the dataset.
//!
//! The random choices come from the micro-batch's RNG: a batch is a pure function of its
//! index, so a resumed run sees the same batches.

use candle_core::{DType, Tensor};
use rand::rngs::StdRng;
use rand::Rng;
use rand::SeedableRng;

use super::vae::LtxVaeEncoder;
use super::wam::{GeAct, GeActBatch, GeActConfig, GeActObservation};
use crate::policy::frames_to_pixels;
use crate::train::data::{data_err, EvalInputs, LeRobotWindows, WindowBatcher};
use crate::train::TrainError;

/// The memory-frame indices of current frame `t` (module docs), sorted, the last one `t`.
pub fn memory_indices(
    t: usize,
    p: usize,
    horizon: usize,
    sample_n_frames: usize,
    rng: &mut StdRng,
) -> Vec<usize> {
    let lo = (t + 1 + horizon).saturating_sub(sample_n_frames);
    let earlier: Vec<usize> = (lo..t).collect();
    let k = p.saturating_sub(1);
    let mut pick: Vec<usize> = if earlier.is_empty() {
        vec![t; k]
    } else if earlier.len() >= k {
        rand::seq::index::sample(rng, earlier.len(), k)
            .into_iter()
            .map(|i| earlier[i])
            .collect()
    } else {
        (0..k)
            .map(|_| earlier[rng.gen_range(0..earlier.len())])
            .collect()
    };
    pick.sort_unstable();
    pick.push(t);
    pick
}

/// GE-Act's batch assembly.
pub struct GeActBatcher {
    vae: LtxVaeEncoder,
    cfg: GeActConfig,
    uncond: Option<Tensor>,
}

impl GeActBatcher {
    /// With the VAE and the model config.
    pub fn new(vae: LtxVaeEncoder, cfg: GeActConfig) -> Self {
        Self {
            vae,
            cfg,
            uncond: None,
        }
    }
}

impl WindowBatcher<GeAct> for GeActBatcher {
    fn batch(
        &mut self,
        data: &mut LeRobotWindows,
        windows: &[(usize, usize)],
        rng: &mut StdRng,
    ) -> Result<GeActBatch, TrainError> {
        let cfg = &self.cfg;
        let (b, t_len, p, v) = (
            windows.len(),
            cfg.action_chunk,
            cfg.n_previous,
            cfg.num_views,
        );
        let (ad, sd) = (data.action_dim(), data.state_dim());
        if ad != cfg.action_dim || ad + sd != cfg.dit.a_in() {
            return Err(data_err(format!(
                "the dataset's {ad} action + {sd} state dims do not fill the model's rows \
                 [a ; s] of {} = action_dim {} + state",
                cfg.dit.a_in(),
                cfg.action_dim
            )));
        }
        let spec = data.spec().clone();
        let [h, w] = spec.image_size;
        let dev = data.device().clone();
        let (mut acts, mut states, mut pix, mut texts, mut masks) =
            (vec![], vec![], vec![], vec![], vec![]);
        for &(ep, t) in windows {
            let len = data.episode_len(ep)?;
            for k in 1..=t_len {
                let f = (t + k).min(len - 1);
                let arow = data.action_row(ep, f).to_vec();
                let srow = data.state_row(ep, f).to_vec();
                acts.extend(
                    arow.iter()
                        .enumerate()
                        .map(|(d, &x)| data.action_stats().normalize(x, d)),
                );
                acts.extend(
                    srow.iter()
                        .enumerate()
                        .map(|(d, &x)| data.state_stats().normalize(x, d)),
                );
            }
            states.extend(std::iter::repeat_n(0f32, ad));
            let s_t = data.state_row(ep, t.min(len - 1)).to_vec();
            states.extend(
                s_t.iter()
                    .enumerate()
                    .map(|(d, &x)| data.state_stats().normalize(x, d)),
            );
            let idx = memory_indices(t.min(len - 1), p, t_len, cfg.sample_n_frames, rng);
            let frames = data.images(ep, &idx)?; // [P][V]
            for view in 0..v {
                let per: Vec<Vec<image::RgbImage>> =
                    frames.iter().map(|f| vec![f[view].clone()]).collect(); // [P][1]
                pix.extend(frames_to_pixels(&per, spec.image_size)); // [3, P, H, W]
            }
            let (c, m) = data.context(ep)?;
            texts.push(c);
            masks.push(m);
        }
        // [(B V), 3, P, H, W] → P one-frame clips per (b, v): [(B V P), 3, 1, H, W]
        let clips = Tensor::from_vec(pix, (b * v, 3, p, h, w), &dev)?
            .permute((0, 2, 1, 3, 4))?
            .reshape((b * v * p, 3, 1, h, w))?;
        let post = self.vae.encode(&clips)?; // [(B V P), C, 1, h', w']
        let noise = crate::wam::randn(rng, post.mean.dims(), &dev)?;
        let z = self.vae.normalize(&self.vae.sample(&post, &noise)?)?;
        let (_, c, _, lh, lw) = z.dims5()?;
        let mem = z
            .reshape((b * v, p, c, lh, lw))?
            .permute((0, 2, 1, 3, 4))?
            .contiguous()?; // [(B V), C, P, h', w']
        let uncond = if cfg.caption_dropout_p > 0.0 {
            if self.uncond.is_none() {
                self.uncond = Some(data.context_of("")?.0.unsqueeze(0)?);
            }
            self.uncond.clone()
        } else {
            None
        };
        Ok(GeActBatch {
            mem_latents: mem,
            actions: Tensor::from_vec(acts, (b, t_len, ad + sd), &dev)?,
            state: cfg
                .add_state
                .then(|| Tensor::from_vec(states, (b, 1, ad + sd), &dev))
                .transpose()?,
            text: Tensor::stack(&texts, 0)?, // [B, Lt, Ct]
            text_mask: Tensor::stack(&masks, 0)?.to_dtype(DType::U8)?, // [B, Lt]
            uncond_text: uncond,
            n_view: v,
        })
    }

    fn eval_inputs(&self, batch: &GeActBatch) -> Result<EvalInputs<GeAct>, TrainError> {
        let (b, t, a) = batch.actions.dims3()?;
        let (bv, c, _, h, w) = batch.mem_latents.dims5()?;
        let dev = batch.actions.device();
        let mut rng = StdRng::seed_from_u64(0x51de_0e7a);
        let video_noise =
            crate::wam::randn(&mut rng, &[bv, c, self.cfg.future_frames(), h, w], dev)?;
        let obs = GeActObservation {
            mem_latents: batch.mem_latents.clone(),
            video_noise,
            state: batch.state.clone(),
            text: batch.text.clone(),
            text_mask: batch.text_mask.clone(),
            n_view: batch.n_view,
        };
        Ok(EvalInputs {
            obs,
            target: batch.actions.narrow(2, 0, self.cfg.action_dim)?,
            valid: Tensor::ones((b, t), DType::F32, dev)?,
            output_dim: a,
            steps: self.cfg.num_inference_steps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memory_frames_are_earlier_sorted_and_end_at_the_current_frame() {
        let mut rng = StdRng::seed_from_u64(0);
        for t in [0usize, 1, 2, 10, 700] {
            let m = memory_indices(t, 4, 36, 500, &mut rng);
            assert_eq!(m.len(), 4);
            assert_eq!(*m.last().unwrap(), t);
            assert!(m.windows(2).all(|w| w[0] <= w[1]), "{m:?}");
            // inside the reference's window [t + 1 + T − 500, t]
            assert!(
                m.iter().all(|&i| i + 500 >= t + 1 + 36 || t + 37 < 500),
                "{m:?}"
            );
        }
        assert_eq!(memory_indices(0, 4, 36, 500, &mut rng), vec![0, 0, 0, 0]);
        // enough earlier frames: distinct
        let m = memory_indices(10, 4, 36, 500, &mut rng);
        assert!(m[0] < m[1] && m[1] < m[2] && m[2] < 10, "{m:?}");
    }
}
