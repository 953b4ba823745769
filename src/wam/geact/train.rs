//! GE-Act as a [`TrainFamily`]: the model YAML (`dit:` + recipe), the recipe's checks (one view
//! per camera at the model's latent grid, the T5 text, the video stride `action_chunk /
//! chunk`), q01/q99 normalisation (and the reference's statistics file), the diffusers
//! transformer directory (local, or `org/name[@rev][:subfolder]` on the hub), the LTX VAE
//! directory, and [`GeActBatcher`].

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{DType, Device};

use super::data::GeActBatcher;
use super::vae::LtxVaeEncoder;
use super::wam::{GeAct, GeActConfig};
use crate::policy::{MinMax, Normalization};
use crate::train::config::{ConfigError, FinetuneConfig, TextSource};
use crate::train::family::{TrainFamily, VaeRef};
use crate::wam::ModelFacts;

/// A diffusers directory named by `arg`: a local directory, or a hub repo
/// `org/name[@rev][:subfolder]` (default subfolder `default_sub`, `""` = the repo root) whose
/// snapshot holds `subfolder/config.json`.
pub fn diffusers_dir(what: &str, arg: &Path, default_sub: &str) -> anyhow::Result<PathBuf> {
    if arg.is_dir() {
        return Ok(arg.to_path_buf());
    }
    let s = arg.to_string_lossy();
    let (id, sub) = match s.split_once(':') {
        Some((i, f)) => (i, f.to_string()),
        None => (s.as_ref(), default_sub.to_string()),
    };
    if !crate::hub::looks_like_repo_id(id) {
        bail!(
            "{what} {}: not a directory (a diffusers folder with config.json) nor a Hugging Face \
             id org/name[@rev][:subfolder]",
            arg.display()
        );
    }
    let marker = if sub.is_empty() {
        "config.json".to_string()
    } else {
        format!("{sub}/config.json")
    };
    let snap = crate::hub::resolve_repo_dir(
        what,
        id,
        None,
        crate::hub::RepoKind::Model,
        &[marker.as_str()],
        &crate::hub::HubOptions::from_env(),
    )?;
    Ok(if sub.is_empty() { snap } else { snap.join(sub) })
}

/// The action and state statistics of a GE-Act statistics file (`libero_all.json`,
/// `scripts/get_statistics.py`): entries `{NAME: {mean, std, min, max, q01, q99}}`; the action
/// entry is the one whose name does not contain `state` or `delta`, the state entry the one
/// containing `state`, each with the dataset's width.
pub fn read_geact_stats(
    path: &Path,
    action_dim: usize,
    state_dim: usize,
) -> anyhow::Result<(MinMax, MinMax)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("data.stats {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("data.stats {}: not JSON", path.display()))?;
    let obj = v.as_object().with_context(|| {
        format!(
            "data.stats {}: expected {{NAME: {{\"q01\": [...], \"q99\": [...], ...}}}}",
            path.display()
        )
    })?;
    let vecf = |e: &serde_json::Value, k: &str| -> Option<Vec<f32>> {
        e.get(k)?
            .as_array()?
            .iter()
            .map(|x| x.as_f64().map(|f| f as f32))
            .collect()
    };
    let pick = |state: bool, want: usize| -> anyhow::Result<MinMax> {
        let mut seen = vec![];
        for (name, e) in obj {
            let is_state = name.contains("state");
            if is_state != state || name.contains("delta") {
                continue;
            }
            let (Some(q01), Some(q99)) = (vecf(e, "q01"), vecf(e, "q99")) else {
                seen.push(format!("{name} (no q01/q99)"));
                continue;
            };
            if q01.len() != want || q99.len() != want {
                seen.push(format!("{name} ({} dims)", q01.len()));
                continue;
            }
            return Ok(MinMax {
                min: vecf(e, "min").unwrap_or_else(|| q01.clone()),
                max: vecf(e, "max").unwrap_or_else(|| q99.clone()),
                q01: Some(q01),
                q99: Some(q99),
            });
        }
        bail!(
            "data.stats {}: no {} entry with q01/q99 of {want} dims (the dataset's width); \
             entries: {seen:?}",
            path.display(),
            if state { "state (`*state*`)" } else { "action" }
        )
    };
    Ok((pick(false, action_dim)?, pick(true, state_dim)?))
}

/// The LTX VAE's spatial factor of the 0.9.x layout (patch 4 × 2³).
const PIXELS_PER_LATENT: usize = 32;

/// GE-Act's training side.
pub struct GeActFamily;

impl TrainFamily for GeActFamily {
    type Model = GeAct;
    type Config = GeActConfig;
    type Batcher = GeActBatcher;

    fn read_config(text: &str) -> anyhow::Result<GeActConfig> {
        Ok(GeActConfig::from_yaml_str(text)?)
    }
    fn facts(cfg: &GeActConfig, _run: &FinetuneConfig) -> ModelFacts {
        cfg.facts()
    }
    fn validate(cfg: &GeActConfig, run: &FinetuneConfig) -> Result<(), ConfigError> {
        let inv = |key: &str, msg: String| ConfigError::Invalid {
            key: key.into(),
            msg,
        };
        let d = &run.data;
        if d.video_cameras.len() != cfg.num_views {
            return Err(inv(
                "data.video_cameras",
                format!(
                    "{} cameras, the GE-Act model config has num_views {} (one view per camera)",
                    d.video_cameras.len(),
                    cfg.num_views
                ),
            ));
        }
        let [h, w] = d.image_size;
        let [gh, gw] = cfg.latent_grid;
        if h != gh * PIXELS_PER_LATENT || w != gw * PIXELS_PER_LATENT {
            return Err(inv(
                "data.image_size",
                format!(
                    "[{h}, {w}], but the model's latent_grid [{gh}, {gw}] at the LTX VAE's ×32 \
                     needs [{}, {}] per camera; set data.image_size: [{}, {}]",
                    gh * PIXELS_PER_LATENT,
                    gw * PIXELS_PER_LATENT,
                    gh * PIXELS_PER_LATENT,
                    gw * PIXELS_PER_LATENT
                ),
            ));
        }
        let stride = cfg.facts().video_frame_stride;
        if d.action_video_freq_ratio != stride {
            return Err(inv(
                "data.action_video_freq_ratio",
                format!(
                    "{}, but GE-Act's clip has a video frame every action_chunk / chunk = {} / {} \
                     = {stride} action steps; set data.action_video_freq_ratio: {stride}",
                    d.action_video_freq_ratio, cfg.action_chunk, cfg.chunk
                ),
            ));
        }
        if d.text_len != cfg.text_len {
            return Err(inv(
                "data.text_len",
                format!(
                    "{}, the model config's text_len is {}",
                    d.text_len, cfg.text_len
                ),
            ));
        }
        if matches!(d.text, TextSource::Umt5Cache { .. }) {
            return Err(inv(
                "data.text",
                "GE-Act conditions on T5-v1.1 states: use {kind: t5_cache, dir: DIR} (written by \
                 `robust-wam encode-text --encoder t5`) or {kind: stand_in}"
                    .into(),
            ));
        }
        if run.model.vae_config.is_some() {
            return Err(inv(
                "model.vae_config",
                "GE-Act's LTX VAE is a diffusers directory with its own config.json; remove \
                 model.vae_config"
                    .into(),
            ));
        }
        if !d.delta_action_dims.is_empty() {
            return Err(inv(
                "data.delta_action_dims",
                "GE-Act clamps the rows past an episode's end (no pad flag), so there is no \
                 padded delta to zero; remove data.delta_action_dims"
                    .into(),
            ));
        }
        Ok(())
    }
    fn normalization() -> Normalization {
        Normalization::Quantile
    }
    fn text_dim(cfg: &GeActConfig) -> usize {
        cfg.dit.caption_channels
    }
    fn sampler_steps(cfg: &GeActConfig) -> usize {
        cfg.num_inference_steps
    }
    fn read_stats(
        path: &Path,
        action_dim: usize,
        state_dim: usize,
    ) -> anyhow::Result<(MinMax, MinMax)> {
        read_geact_stats(path, action_dim, state_dim)
    }
    fn load(
        cfg: &GeActConfig,
        run: &FinetuneConfig,
        device: &Device,
        dtype: DType,
    ) -> anyhow::Result<GeAct> {
        Ok(match &run.model.checkpoint {
            Some(p) => {
                let dir = diffusers_dir("model.checkpoint", p, "")?;
                let dit = super::checkpoint::load_dir(&dir, Some(&cfg.dit), device, dtype)
                    .with_context(|| format!("model.checkpoint {}", p.display()))?;
                GeAct::new(dit, cfg)?
            }
            None => GeAct::random(cfg, run.model.init_seed, device, dtype)?,
        })
    }
    fn vae(run: &FinetuneConfig) -> anyhow::Result<VaeRef> {
        let p = run.model.vae.as_ref().context(
            "model.vae: the LTX VAE directory is needed to encode frames (e.g. \
             Lightricks/LTX-Video:vae)",
        )?;
        let dir = diffusers_dir("model.vae", p, "vae")?;
        Ok(VaeRef {
            path: crate::commands::finetune::absolute(&dir),
            config: serde_json::Value::Null,
        })
    }
    fn batcher(
        cfg: &GeActConfig,
        _run: &FinetuneConfig,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<GeActBatcher> {
        let enc = LtxVaeEncoder::from_dir(&vae.path, device, DType::F32)
            .with_context(|| format!("model.vae {}", vae.path.display()))?;
        if enc.config().latent_channels != cfg.dit.in_channels {
            bail!(
                "model.vae {}: {} latent channels, the DiT's in_channels is {}",
                vae.path.display(),
                enc.config().latent_channels,
                cfg.dit.in_channels
            );
        }
        if enc.config().spatial_factor() != PIXELS_PER_LATENT {
            bail!(
                "model.vae {}: spatial factor ×{}, GE-Act's recipe assumes ×{PIXELS_PER_LATENT}",
                vae.path.display(),
                enc.config().spatial_factor()
            );
        }
        Ok(GeActBatcher::new(enc, cfg.clone()))
    }
    fn into_policy(
        model: GeAct,
        vae: &VaeRef,
        device: &Device,
    ) -> anyhow::Result<Box<dyn crate::policy::PolicyModel>> {
        let enc = LtxVaeEncoder::from_dir(&vae.path, device, DType::F32)
            .with_context(|| format!("model.vae {}", vae.path.display()))?;
        Ok(Box::new(super::policy::GeActPolicy::new(model, enc)))
    }
}
