//! The diffusers model-directory layout the families share (GE-Act's and LingBot-VA's
//! transformers, the LTX and Wan2.2 VAEs): `config.json` + `diffusion_pytorch_model.safetensors`,
//! or the shards its `.index.json` names.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::wam::{Result, WamError};

/// The single-file weights name.
pub const WEIGHTS: &str = "diffusion_pytorch_model.safetensors";
/// The sharded index name.
pub const INDEX: &str = "diffusion_pytorch_model.safetensors.index.json";

fn ck(path: &Path, msg: impl Into<String>) -> WamError {
    WamError::Checkpoint {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

fn io(path: &Path, source: std::io::Error) -> WamError {
    WamError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The safetensors files of a diffusers directory: the single file, or every shard the index
/// names (each once, in index order). `what` names the expected directory in the error (e.g.
/// "a GE-Act transformer directory").
pub fn weight_files(dir: &Path, what: &str) -> Result<Vec<PathBuf>> {
    let single = dir.join(WEIGHTS);
    if single.is_file() {
        return Ok(vec![single]);
    }
    let ip = dir.join(INDEX);
    if !ip.is_file() {
        return Err(ck(
            dir,
            format!("neither {WEIGHTS} nor {INDEX} is there: is this {what}?"),
        ));
    }
    let shards = crate::util::index_shard_names(&ip).map_err(|m| ck(&ip, m))?;
    Ok(shards.iter().map(|s| dir.join(s)).collect())
}

/// Read every tensor of a diffusers directory (or of one `.safetensors` file) on the CPU; a
/// tensor in two shards is an error.
pub fn read_tensors(path: &Path, what: &str) -> Result<HashMap<String, Tensor>> {
    let files = if path.is_dir() {
        weight_files(path, what)?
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

/// Write `config.json` (`config_json`, as the family serialised it) and
/// `diffusion_pytorch_model.safetensors` (metadata `{"format": "pt"}`, the tensors in their own
/// dtype, on the CPU) into `dir`, each under a temporary name first.
pub fn write_dir(dir: &Path, config_json: &str, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let cp = dir.join("config.json");
    crate::util::atomic_write(&cp, config_json.as_bytes()).map_err(|e| io(&cp, e))?;
    let wp = dir.join(WEIGHTS);
    let cpu: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(k, t)| Ok((k.clone(), t.to_device(&Device::Cpu)?)))
        .collect::<Result<_>>()?;
    let meta: HashMap<String, String> = [("format".to_string(), "pt".to_string())].into();
    crate::util::write_safetensors(&wp, cpu.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| io(&wp, e))
}
