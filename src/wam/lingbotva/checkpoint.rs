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

/// The single-file weights name.
pub const WEIGHTS: &str = "diffusion_pytorch_model.safetensors";
/// The sharded index name.
pub const INDEX: &str = "diffusion_pytorch_model.safetensors.index.json";

fn io(path: &Path, source: std::io::Error) -> WamError {
    WamError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn ck(path: &Path, msg: impl Into<String>) -> WamError {
    WamError::Checkpoint {
        path: path.display().to_string(),
        msg: msg.into(),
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
    let single = dir.join(WEIGHTS);
    if single.is_file() {
        return Ok(vec![single]);
    }
    let ip = dir.join(INDEX);
    if !ip.is_file() {
        return Err(ck(
            dir,
            format!(
                "neither {WEIGHTS} nor {INDEX} is there: is this a LingBot-VA transformer/ \
                 directory?"
            ),
        ));
    }
    let shards = crate::util::index_shard_names(&ip).map_err(|m| ck(&ip, m))?;
    Ok(shards.iter().map(|s| dir.join(s)).collect())
}

/// Read every tensor of a checkpoint directory (or of one `.safetensors` file) on the CPU.
pub fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>> {
    let files = if path.is_dir() {
        weight_files(path)?
    } else {
        vec![path.to_path_buf()]
    };
    let mut all = HashMap::new();
    for f in files {
        let t = candle_core::safetensors::load(&f, &Device::Cpu)
            .map_err(|e| ck(&f, format!("cannot read safetensors: {e}")))?;
        for (k, v) in t {
            if all.insert(k.clone(), v).is_some() {
                return Err(ck(&f, format!("tensor `{k}` is in two shards")));
            }
        }
    }
    Ok(all)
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
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let mut c = cfg.clone();
    c.other
        .entry("_class_name".into())
        .or_insert_with(|| "WanTransformer3DModel".into());
    c.other
        .entry("_diffusers_version".into())
        .or_insert_with(|| "0.36.0".into());
    let text = serde_json::to_string_pretty(&c).map_err(|e| WamError::Config(e.to_string()))?;
    let cp = dir.join("config.json");
    crate::util::atomic_write(&cp, text.as_bytes()).map_err(|e| io(&cp, e))?;
    let wp = dir.join(WEIGHTS);
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_device(&Device::Cpu)?)))
        .collect::<Result<_>>()?;
    let meta: HashMap<String, String> = [("format".to_string(), "pt".to_string())].into();
    crate::util::write_safetensors(&wp, cpu.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| io(&wp, e))?;
    Ok(())
}
