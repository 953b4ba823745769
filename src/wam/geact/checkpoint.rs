//! GE-Act checkpoints in the reference's format (ARCHITECTURE §13): a diffusers directory with
//! `config.json` and `diffusion_pytorch_model.safetensors` (or a sharded
//! `diffusion_pytorch_model.safetensors.index.json`), keys exactly
//! `LTXVideoTransformer3DModel.state_dict()`.
//!
//! The reference's `config.json` omits the action-expert settings (`action_in_channels`,
//! `action_out_channels`, `action_num_attention_heads`, `action_attention_head_dim`); the head
//! count cannot be inferred from the tensors (512 = 16×32 = 8×64), so they come from the model
//! config and must agree with `config.json` where it has them. Our writer adds them to
//! `config.json` (the reference rebuilds the model from its YAML and ignores them).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::GeActDitConfig;
use super::model::GeActDit;
use crate::wam::{Result, WamError};

pub use crate::wam::diffusers::{INDEX, WEIGHTS};

fn io(path: &Path, source: std::io::Error) -> WamError {
    WamError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Read `<dir>/config.json`.
pub fn read_config(dir: &Path) -> Result<GeActDitConfig> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    GeActDitConfig::from_json_str(&text, &p.display().to_string())
}

/// The safetensors files of a checkpoint directory: the single file, or every shard the index
/// names (each once, in index order).
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    crate::wam::diffusers::weight_files(dir, "a GE-Act transformer directory")
}

/// Read every tensor of a checkpoint directory (or of one `.safetensors` file) on the CPU.
pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    crate::wam::diffusers::read_tensors(path, "a GE-Act transformer directory")
}

/// The config of a checkpoint directory with the action-expert settings filled from `model`
/// (the model config's `dit:`); `config.json` wins where `model` is `None`.
pub fn resolve_config(dir: &Path, model: Option<&GeActDitConfig>) -> Result<GeActDitConfig> {
    let file = read_config(dir)?;
    let cfg = match model {
        Some(m) => {
            let merged = file.with_action_settings(m).map_err(|e| {
                WamError::Config(format!(
                    "{}/config.json vs the model config: {e}",
                    dir.display()
                ))
            })?;
            // the rest of the architecture must agree too
            let (a, b) = (merged.architecture(), m.architecture());
            if a != b {
                return Err(WamError::Config(format!(
                    "{}/config.json describes another model than the model config:\n  config.json: {}\n  model config: {}",
                    dir.display(),
                    serde_json::to_string(&a).unwrap_or_default(),
                    serde_json::to_string(&b).unwrap_or_default()
                )));
            }
            merged
        }
        None => file,
    };
    cfg.validate()
        .map_err(|e| WamError::Config(format!("{}/config.json: {e}", dir.display())))?;
    Ok(cfg)
}

/// Load a diffusers GE-Act transformer directory (strict keys).
pub fn load_dir(
    dir: &Path,
    model: Option<&GeActDitConfig>,
    device: &Device,
    dtype: DType,
) -> Result<GeActDit> {
    let cfg = resolve_config(dir, model)?;
    let tensors = read_tensors(dir)?;
    GeActDit::from_tensors(&cfg, tensors, &dir.display().to_string(), device, dtype)
}

/// Write `config.json` (the reference's keys plus the action-expert settings) and
/// `diffusion_pytorch_model.safetensors` (metadata `{"format": "pt"}`) into `dir`, each under a
/// temporary name first.
pub fn save_dir(
    cfg: &GeActDitConfig,
    tensors: &BTreeMap<String, Tensor>,
    dir: &Path,
) -> Result<()> {
    let mut c = cfg.clone();
    c.other
        .entry("_class_name".into())
        .or_insert_with(|| "LTXVideoTransformer3DModel".into());
    c.other
        .entry("_diffusers_version".into())
        .or_insert_with(|| "0.32.0".into());
    let text = serde_json::to_string_pretty(&c).map_err(|e| WamError::Config(e.to_string()))?;
    crate::wam::diffusers::write_dir(dir, &text, tensors)
}
