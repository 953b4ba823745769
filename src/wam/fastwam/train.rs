//! FastWAM as a [`TrainFamily`]: the model config YAML, the recipe's checks (the cameras side
//! by side in one frame, a multiple of the VAE's ×16 × the patch), min/max normalisation, the
//! `.pt` / safetensors checkpoint (local or a hub id), the Wan2.2 VAE file and its
//! `model.vae_config`, and [`FastWamBatcher`].

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Device};

use super::config::FastWamConfig;
use super::data::FastWamBatcher;
use super::vae::VaeConfig;
use super::FastWam;
use crate::policy::{MinMax, Normalization};
use crate::train::config::{ConfigError, FinetuneConfig};
use crate::train::family::{TrainFamily, VaeRef};
use crate::wam::ModelFacts;

/// The file names a `model.checkpoint` repo id without `:file` is searched for.
pub const CHECKPOINT_FILE_NAMES: &[&str] = &[
    "model.safetensors",
    "fastwam.pt",
    "model.pt",
    "pytorch_model.bin",
];

/// The local file of `model.checkpoint`: a file as given, or a Hugging Face id
/// `org/name[@rev]` (the first of [`CHECKPOINT_FILE_NAMES`]) / `org/name[@rev]:file`.
pub fn checkpoint_file(p: &Path) -> anyhow::Result<PathBuf> {
    Ok(crate::hub::resolve_weights_file(
        "model.checkpoint",
        &p.to_string_lossy(),
        CHECKPOINT_FILE_NAMES,
        &crate::hub::HubOptions::from_env(),
    )?)
}

/// `model.vae_config` as the Wan2.2 VAE's architecture.
pub fn vae_config(run: &FinetuneConfig) -> anyhow::Result<VaeConfig> {
    let v =
        run.model.vae_config.clone().context(
            "model.vae_config: the VAE architecture is needed (dim, z_dim, dim_mult, …)",
        )?;
    serde_yaml::from_value(v).context("model.vae_config")
}

/// FastWAM's training side.
pub struct FastWamFamily;

impl TrainFamily for FastWamFamily {
    type Model = FastWam;
    type Config = FastWamConfig;
    type Batcher = FastWamBatcher;

    fn read_config(text: &str) -> anyhow::Result<FastWamConfig> {
        Ok(FastWamConfig::from_yaml_str(text)?)
    }
    fn facts(cfg: &FastWamConfig, run: &FinetuneConfig) -> ModelFacts {
        cfg.facts(run.data.action_video_freq_ratio)
    }
    fn validate(cfg: &FastWamConfig, run: &FinetuneConfig) -> Result<(), ConfigError> {
        run.validate_image_size(cfg.pixel_multiple(), true)
    }
    fn normalization() -> Normalization {
        Normalization::MinMax
    }
    fn text_dim(cfg: &FastWamConfig) -> usize {
        cfg.video_dit_config.text_dim
    }
    fn sampler_steps(cfg: &FastWamConfig) -> usize {
        cfg.num_inference_steps
    }
    fn read_stats(
        path: &Path,
        action_dim: usize,
        state_dim: usize,
    ) -> anyhow::Result<(MinMax, MinMax)> {
        super::stats::read_dataset_stats(path, action_dim, state_dim)
    }
    fn load(
        cfg: &FastWamConfig,
        run: &FinetuneConfig,
        device: &Device,
        dtype: DType,
    ) -> anyhow::Result<FastWam> {
        Ok(match &run.model.checkpoint {
            Some(p) => FastWam::load(cfg, &checkpoint_file(p)?, device, dtype)
                .with_context(|| format!("model.checkpoint {}", p.display()))?,
            None => FastWam::random(cfg, run.model.init_seed, device, dtype)?,
        })
    }
    fn vae(run: &FinetuneConfig) -> anyhow::Result<VaeRef> {
        let p = run
            .model
            .vae
            .as_ref()
            .context("model.vae: the VAE weights are needed to encode frames")?;
        let c = vae_config(run)?;
        let path = if crate::commands::finetune::is_hub_id(p) {
            crate::hub::resolve_weights_file(
                "model.vae",
                &p.to_string_lossy(),
                crate::policy::VAE_FILE_NAMES,
                &crate::hub::HubOptions::from_env(),
            )?
        } else {
            crate::commands::finetune::absolute(p)
        };
        Ok(VaeRef {
            path,
            config: serde_json::to_value(c)?,
        })
    }
    fn batcher(
        cfg: &FastWamConfig,
        run: &FinetuneConfig,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<FastWamBatcher> {
        let vc: VaeConfig = serde_json::from_value(vae.config.clone())?;
        let enc = crate::policy::load_vae(&vae.path, &vc, device)
            .with_context(|| format!("model.vae {}", vae.path.display()))?;
        Ok(FastWamBatcher::new(
            enc,
            cfg.action_horizon,
            run.data.action_video_freq_ratio,
            cfg.num_inference_steps,
        ))
    }
    fn into_policy(
        model: FastWam,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<Box<dyn crate::policy::PolicyModel>> {
        let vc: VaeConfig = serde_json::from_value(vae.config.clone())?;
        let enc = crate::policy::load_vae(&vae.path, &vc, device)
            .with_context(|| format!("model.vae {}", vae.path.display()))?;
        Ok(Box::new(super::policy::FastWamPolicy::new(model, enc)))
    }
}
