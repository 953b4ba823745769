//! LingBot-VA checkpoints in the reference's format (ARCHITECTURE §13, §14): a diffusers
//! `transformer/` directory with `config.json` and `diffusion_pytorch_model.safetensors` (or a
//! sharded `diffusion_pytorch_model.safetensors.index.json`), keys exactly
//! `WanTransformer3DModel.state_dict()` (29 + 27·L tensors, no buffers).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::LingBotVaConfig;
use super::model::LingBotVaDit;
use crate::wam::{Result, WamError};

pub use crate::wam::diffusers::{INDEX, WEIGHTS};

fn io(path: &Path, source: std::io::Error) -> WamError {
    WamError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Read and validate `<dir>/config.json`.
pub fn read_config(dir: &Path) -> Result<LingBotVaConfig> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    let cfg = LingBotVaConfig::from_json_str(&text, &p.display().to_string())?;
    if let Some(c) = cfg.other.get("_class_name").and_then(|v| v.as_str()) {
        if c != "WanTransformer3DModel" {
            return Err(WamError::Config(format!(
                "{}: _class_name `{c}`; a LingBot-VA transformer is `WanTransformer3DModel` \
                 (point at the checkpoint's transformer/ directory)",
                p.display()
            )));
        }
    }
    cfg.validate()
        .map_err(|e| WamError::Config(format!("{}: {e}", p.display())))?;
    Ok(cfg)
}

/// The safetensors files of a checkpoint directory: the single file, or every shard the index
/// names (each once, in index order).
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    crate::wam::diffusers::weight_files(dir, "a LingBot-VA transformer/ directory")
}

/// Read every tensor of a checkpoint directory (or of one `.safetensors` file) on the CPU.
pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    crate::wam::diffusers::read_tensors(path, "a LingBot-VA transformer/ directory")
}

/// Load a diffusers LingBot-VA transformer directory (strict keys: every missing, unexpected
/// or mis-shaped tensor is named).
pub fn load_dir(dir: &Path, device: &Device, dtype: DType) -> Result<LingBotVaDit> {
    let cfg = read_config(dir)?;
    let tensors = read_tensors(dir)?;
    LingBotVaDit::from_tensors(&cfg, tensors, &dir.display().to_string(), device, dtype)
}

/// Write `config.json` and `diffusion_pytorch_model.safetensors` (metadata
/// `{"format": "pt"}`, the tensors in their own dtype) into `dir`, each under a temporary name
/// first, so `WanTransformer3DModel.from_pretrained(dir)` loads them back.
pub fn save_dir(
    cfg: &LingBotVaConfig,
    tensors: &BTreeMap<String, Tensor>,
    dir: &Path,
) -> Result<()> {
    let mut c = cfg.clone();
    c.other
        .entry("_class_name".into())
        .or_insert_with(|| "WanTransformer3DModel".into());
    c.other
        .entry("_diffusers_version".into())
        .or_insert_with(|| "0.36.0".into());
    let text = serde_json::to_string_pretty(&c).map_err(|e| WamError::Config(e.to_string()))?;
    crate::wam::diffusers::write_dir(dir, &text, tensors)
}
