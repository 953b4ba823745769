//! FastWAM's training batches (shared/fastwam/ARCHITECTURE.md §11), assembled from the
//! family-free [`LeRobotWindows`]. Per window `(episode, t)`:
//! - pixel frames `t + r·n`, n = 0..L/r (r = `action_video_freq_ratio`), each index past the
//!   episode's last frame clamped to it (the last frame replicated) and flagged in
//!   `image_is_pad`; each camera resized to `image_size` (bilinear, `image::imageops` Triangle —
//!   not antialiased like torchvision's Resize: exact only when no resize is needed), the cameras
//!   concatenated side by side, mapped to [−1, 1] and VAE-encoded (posterior mean);
//! - actions at `t .. t+L−1` and the proprio rows, clamped and flagged the same way,
//!   min/max-normalised with the dataset-wide statistics:
//!   `clamp((x − min)·2/(max − min) − 1, −5, 5)`, or `x − min` where `max − min < 1e−4`;
//!   before normalising, the `delta_action_dims` of padded action steps are set to 0 (the
//!   reference's `delta_action_dim_mask`: a padded *delta* action means "do not move");
//! - text: the run's text context (umT5 cache or the stand-in), mask all ones.

use candle_core::{DType, Tensor};
use rand::rngs::StdRng;

use super::vae::WanVaeEncoder;
use super::{FastWam, FastWamBatch, FastWamObservation};
use crate::policy::frames_to_pixels;
use crate::train::data::{EvalInputs, LeRobotWindows, WindowBatcher};
use crate::train::TrainError;

/// FastWAM's batch assembly.
pub struct FastWamBatcher {
    vae: WanVaeEncoder,
    horizon: usize,
    ratio: usize,
    steps: usize,
}

impl FastWamBatcher {
    /// With the VAE, the horizon L, the actions per video frame r and the sampler steps.
    pub fn new(vae: WanVaeEncoder, horizon: usize, ratio: usize, steps: usize) -> Self {
        Self {
            vae,
            horizon,
            ratio,
            steps,
        }
    }
}

impl WindowBatcher<FastWam> for FastWamBatcher {
    fn batch(
        &mut self,
        data: &mut LeRobotWindows,
        windows: &[(usize, usize)],
        _rng: &mut StdRng,
    ) -> Result<FastWamBatch, TrainError> {
        let b = windows.len();
        let l = self.horizon;
        let (ad, sd) = (data.action_dim(), data.state_dim());
        let spec = data.spec().clone();
        let n_pix = l / self.ratio + 1;
        let (mut videos, mut ipad, mut acts, mut apad, mut props, mut ctx) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        let [h, w] = spec.image_size;
        let c = spec.video_cameras.len();
        for &(ep, t) in windows {
            let len = data.episode_len(ep)?;
            let idx: Vec<usize> = (0..n_pix).map(|i| t + i * self.ratio).collect();
            ipad.extend(idx.iter().map(|&i| u8::from(i >= len)));
            let idx: Vec<usize> = idx.iter().map(|&i| i.min(len - 1)).collect();
            let frames = data.images(ep, &idx)?;
            let buf = frames_to_pixels(&frames, spec.image_size);
            videos.push(Tensor::from_vec(buf, (3, n_pix, h, w * c), data.device())?);
            for i in 0..l {
                let f = (t + i).min(len - 1);
                let padded = t + i >= len;
                apad.push(u8::from(padded));
                let arow = data.action_row(ep, f);
                for (d, &x) in arow.iter().enumerate().take(ad) {
                    let x = if padded && spec.delta_action_dims.contains(&d) {
                        0.0
                    } else {
                        x
                    };
                    acts.push(data.action_stats().normalize(x, d));
                }
                let srow = data.state_row(ep, f);
                for (d, &x) in srow.iter().enumerate().take(sd) {
                    props.push(data.state_stats().normalize(x, d));
                }
            }
            ctx.push(data.context(ep)?.0);
        }
        let dev = data.device();
        let text_len = spec.text.context_len();
        let video = Tensor::stack(&videos, 0)?; // [B, 3, T, H, W·C]
        let latents = self.vae.encode(&video)?.latents; // [B, z, F, h, w]
        Ok(FastWamBatch {
            clean_latents: latents,
            action: Tensor::from_vec(acts, (b, l, ad), dev)?,
            context: Tensor::stack(&ctx, 0)?, // [B, text_len, text_dim]
            context_mask: Tensor::ones((b, text_len), DType::U8, dev)?,
            proprio: Tensor::from_vec(props, (b, l, sd), dev)?,
            image_is_pad: Some(Tensor::from_vec(ipad, (b, n_pix), dev)?),
            action_is_pad: Some(Tensor::from_vec(apad, (b, l), dev)?),
        })
    }

    fn eval_inputs(&self, batch: &FastWamBatch) -> Result<EvalInputs<FastWam>, TrainError> {
        let (b, l, a) = batch.action.dims3()?;
        let dev = batch.action.device();
        let obs = FastWamObservation {
            first_frame_latents: batch.clean_latents.narrow(2, 0, 1)?, // [B, z, 1, h, w]
            context: batch.context.clone(),
            context_mask: batch.context_mask.clone(),
            proprio: batch.proprio.narrow(1, 0, 1)?.squeeze(1)?, // [B, P]
        };
        let valid = match &batch.action_is_pad {
            Some(p) => (1.0 - p.to_dtype(DType::F32)?)?,
            None => Tensor::ones((b, l), DType::F32, dev)?,
        }; // [B, L]
        Ok(EvalInputs {
            obs,
            target: batch.action.clone(),
            valid,
            output_dim: a,
            steps: self.steps,
        })
    }
}
