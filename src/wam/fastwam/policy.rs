//! FastWAM as a [`PolicyModel`]: the cameras side by side in one frame through the Wan2.2 VAE
//! (`encode_image`), the normalised proprio row, the text context, and the 10-step Euler sampler
//! with the video KV cache.
//!
//! A [`Prepared`] observation holds `[first_frame_latents [1, z, 1, h, w], context [1, Lt, D],
//! context_mask [1, Lt], proprio [1, P]]`.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use image::RgbImage;

use super::config::FastWamConfig;
use super::vae::{VaeConfig, WanVaeEncoder};
use super::{FastWam, FastWamObservation};
use crate::policy::{
    cat_prepared, frames_to_pixels, load_vae, vae_hint, PolicyError, PolicyModel, PolicySpec,
    Prepared, Result,
};
use crate::wam::{ExtraActionTokens, WorldActionModel};

/// FastWAM with its VAE, as a policy.
pub struct FastWamPolicy {
    model: FastWam,
    vae: WanVaeEncoder,
}

impl FastWamPolicy {
    /// From a model and its VAE.
    pub fn new(model: FastWam, vae: WanVaeEncoder) -> Self {
        Self { model, vae }
    }

    /// From a policy directory's parts: the model config file, the WAM tensors (strict), the
    /// VAE weights and `policy.json`'s `vae_config`.
    pub fn load(
        spec: &PolicySpec,
        config: &Path,
        tensors: HashMap<String, Tensor>,
        weights: &Path,
        vae: &Path,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let mcfg = crate::policy::read_model_config(config)?;
        let vcfg: VaeConfig =
            serde_json::from_value(spec.vae_config.clone()).map_err(|e| PolicyError::File {
                path: config.with_file_name(crate::policy::POLICY_JSON),
                msg: format!("vae_config: {e} (FastWAM needs the Wan2.2 VAE's architecture)"),
            })?;
        let model = FastWam::from_tensors(
            &mcfg,
            tensors,
            &weights.display().to_string(),
            device,
            dtype,
        )?;
        let vae = load_vae(vae, &vcfg, device).map_err(vae_hint)?;
        Ok(Self { model, vae })
    }

    /// The model.
    pub fn model(&self) -> &FastWam {
        &self.model
    }

    /// The model config.
    pub fn config(&self) -> &FastWamConfig {
        self.model.config()
    }
}

impl PolicyModel for FastWamPolicy {
    fn family(&self) -> &'static str {
        self.model.family()
    }
    fn horizon(&self) -> usize {
        self.model.action_horizon()
    }
    fn output_dim(&self) -> usize {
        self.model.action_dim()
    }
    fn action_dim(&self) -> usize {
        self.model.action_dim()
    }
    fn proprio_dim(&self) -> usize {
        self.model.config().proprio_dim
    }
    fn action_width(&self) -> usize {
        self.model.action_width()
    }
    fn text_dim(&self) -> usize {
        self.model.config().video_dit_config.text_dim
    }
    fn default_steps(&self) -> usize {
        self.model.config().num_inference_steps
    }
    fn action_offset(&self) -> usize {
        0
    }
    fn device(&self) -> &Device {
        self.model.device()
    }
    fn dtype(&self) -> DType {
        self.model.dtype()
    }

    /// # Shapes
    /// → first-frame latents `[1, z, 1, H/16, W·C/16]`, context `[1, Lt, D]`, mask `[1, Lt]`,
    /// proprio `[1, P]`.
    fn prepare(
        &self,
        images: &[RgbImage],
        image_size: [usize; 2],
        state: &[f32],
        context: &Tensor,
        context_mask: &Tensor,
        _seed: u64,
    ) -> Result<Prepared> {
        let dev = self.model.device();
        let [h, w] = image_size;
        let c = images.len();
        let pix = frames_to_pixels(&[images.to_vec()], image_size);
        let image = Tensor::from_vec(pix, (1, 3, 1, h, w * c), dev)?.squeeze(2)?; // [1, 3, H, W·C]
        let latents = self.vae.encode_image(&image)?; // [1, z, 1, h, w]
        let proprio = Tensor::from_vec(state.to_vec(), (1, state.len()), dev)?;
        Ok(Prepared {
            tensors: vec![
                latents,
                context.unsqueeze(0)?,
                context_mask.to_dtype(DType::U8)?.unsqueeze(0)?,
                proprio,
            ],
        })
    }

    fn sample(
        &self,
        obs: &[Prepared],
        noise: &Tensor,
        steps: usize,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<Tensor> {
        let t = cat_prepared(obs)?;
        if t.len() != 4 {
            return Err(PolicyError::Input(format!(
                "a FastWAM observation has 4 tensors, got {}",
                t.len()
            )));
        }
        let o = FastWamObservation {
            first_frame_latents: t[0].clone(), // [B, z, 1, h, w]
            context: t[1].clone(),             // [B, Lt, D]
            context_mask: t[2].clone(),        // [B, Lt]
            proprio: t[3].clone(),             // [B, P]
        };
        Ok(self.model.sample_actions(&o, noise, steps, extra)?)
    }
}
