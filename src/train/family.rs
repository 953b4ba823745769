//! What `finetune` needs from a WAM family besides the [`WorldActionModel`] trait: its model
//! config, the checks of a run config against it, its normalisation, its checkpoint loading,
//! its VAE and its batch assembly. Each family implements [`TrainFamily`] in
//! `src/wam/<family>/train.rs`; the trainer and this module never name one.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};

use super::config::{ConfigError, FinetuneConfig};
use super::data::{MinMax, Normalization, WindowBatcher};
use crate::wam::{ModelFacts, WorldActionModel};

/// The VAE a run uses, as `policy.json` records it.
#[derive(Debug, Clone)]
pub struct VaeRef {
    /// The local weights (a file or a directory, resolved from a hub id when one was given).
    pub path: PathBuf,
    /// The architecture in the family's own keys (`null` when the VAE carries its config).
    pub config: serde_json::Value,
}

/// A WAM family as `finetune` drives it.
pub trait TrainFamily {
    /// The model.
    type Model: WorldActionModel + 'static;
    /// The model config (`model.config`).
    type Config: Clone;
    /// The batch assembly.
    type Batcher: WindowBatcher<Self::Model> + Send + 'static;

    /// Parse the model config (YAML text); errors name the key.
    fn read_config(text: &str) -> anyhow::Result<Self::Config>;
    /// The facts a run must agree with (widths, horizon, video frame stride).
    fn facts(cfg: &Self::Config, run: &FinetuneConfig) -> ModelFacts;
    /// The family's own checks of the run config (image size, cameras, text width, VAE keys),
    /// before any data or weights are read.
    fn validate(cfg: &Self::Config, run: &FinetuneConfig) -> Result<(), ConfigError>;
    /// How the action and proprio columns are normalised.
    fn normalization() -> Normalization;
    /// The text context width.
    fn text_dim(cfg: &Self::Config) -> usize;
    /// The sampler steps of the model config.
    fn sampler_steps(cfg: &Self::Config) -> usize;
    /// Read `data.stats` (the base checkpoint's own statistics file) for columns of these
    /// widths.
    fn read_stats(
        path: &Path,
        action_dim: usize,
        state_dim: usize,
    ) -> anyhow::Result<(MinMax, MinMax)>;
    /// The model: `model.checkpoint` (the family's format, a local path or a hub id) or the
    /// seeded random init.
    fn load(
        cfg: &Self::Config,
        run: &FinetuneConfig,
        device: &Device,
        dtype: DType,
    ) -> anyhow::Result<Self::Model>;
    /// The run's VAE (`model.vae`, `model.vae_config`).
    fn vae(run: &FinetuneConfig) -> anyhow::Result<VaeRef>;
    /// The batch assembly, with the VAE loaded on `device`.
    fn batcher(
        cfg: &Self::Config,
        run: &FinetuneConfig,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<Self::Batcher>;
    /// The model with its VAE (loaded on `device`) as a policy.
    fn into_policy(
        model: Self::Model,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<Box<dyn crate::policy::PolicyModel>>;
}
