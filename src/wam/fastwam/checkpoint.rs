//! FastWAM checkpoints: the reference's `torch.save` payload (`FastWAM.save_checkpoint`: a dict
//! with `"mot"` = `MoT.state_dict()`, `"proprio_encoder"`, `"step"`, `"torch_dtype"`) and a
//! safetensors form with the same tensors under `mot.<key>` / `proprio_encoder.<key>`.
//!
//! Unlike the reference (`strict=False`), loading is strict: every missing, unexpected or
//! mis-shaped tensor is an error naming it.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};

use crate::torch_pt::{self, PtRef, PtTensor, PtValue};

use crate::wam::{Result, WamError};

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Checkpoint {
    /// Tensors under `mot.<MoT key>` and `proprio_encoder.<key>`.
    pub tensors: HashMap<String, Tensor>,
    /// Training step, when the payload has one.
    pub step: Option<i64>,
    /// The payload's `torch_dtype` string (e.g. `"torch.bfloat16"`), when present.
    pub torch_dtype: Option<String>,
}

fn ck_err(path: &Path, msg: impl Into<String>) -> WamError {
    WamError::Checkpoint {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

pub use crate::wam::check_strict;

/// Read a checkpoint: `.pt`/`.pth`/`.bin` as the torch payload, `.safetensors` as named tensors
/// (keys `mot.*`, `proprio_encoder.*`; extra non-model keys are kept and rejected by the strict
/// check).
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "safetensors" => {
            let tensors = candle_core::safetensors::load(path, &Device::Cpu)
                .map_err(|e| ck_err(path, e.to_string()))?;
            Ok(Checkpoint {
                tensors,
                step: None,
                torch_dtype: None,
            })
        }
        "pt" | "pth" | "bin" => read_payload(path),
        _ => Err(ck_err(
            path,
            "unknown checkpoint extension; use .pt (the reference payload) or .safetensors",
        )),
    }
}

/// Read the reference's `.pt` payload (through [`crate::torch_pt`]). Non-tensor entries of the
/// state dicts (a state dict's `_metadata`) are skipped.
pub fn read_payload(path: &Path) -> Result<Checkpoint> {
    let file = torch_pt::read_pt_value(path).map_err(|e| ck_err(path, e))?;
    let PtValue::Dict(top) = file.root else {
        return Err(ck_err(path, "payload is not a dict"));
    };
    let top_keys: Vec<&String> = top.iter().map(|(k, _)| k).collect();
    for need in ["mot", "proprio_encoder"] {
        if !top_keys.iter().any(|k| *k == need) {
            return Err(ck_err(
                path,
                format!(
                    "payload has no `{need}` entry (keys: {top_keys:?}); expected FastWAM.save_checkpoint's dict"
                ),
            ));
        }
    }
    let (mut step, mut torch_dtype, mut tensors) = (None, None, HashMap::new());
    for (k, v) in top {
        match (k.as_str(), v) {
            ("step", PtValue::Int(i)) => step = Some(i),
            ("torch_dtype", PtValue::Str(s)) => torch_dtype = Some(s),
            ("mot" | "proprio_encoder", PtValue::Dict(entries)) => {
                for (name, v) in entries {
                    if let PtValue::Tensor(t) = v {
                        let t = t
                            .to_tensor(&Device::Cpu)
                            .map_err(|e| ck_err(path, format!("{k}.{name}: {e}")))?;
                        tensors.insert(format!("{k}.{name}"), t);
                    }
                }
            }
            ("mot" | "proprio_encoder", _) => {
                return Err(ck_err(
                    path,
                    format!("`{k}` is not a state dict (a dict of tensors)"),
                ))
            }
            _ => {}
        }
    }
    Ok(Checkpoint {
        tensors,
        step,
        torch_dtype,
    })
}

/// Write the tensors as safetensors under the reference's keys (`mot.<MoT key>`,
/// `proprio_encoder.<key>`), written atomically (temp file + rename).
pub fn save_safetensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let map: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    crate::util::write_safetensors(path, &map, None).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Write the reference's `torch.save` payload (`FastWAM.save_checkpoint`): a dict with `"mot"`
/// (keys without the `mot.` prefix), `"step"`, `"torch_dtype"` and `"proprio_encoder"`, tensors
/// cast to `dtype` (F32, BF16 or F16), in torch's zip layout (through [`crate::torch_pt`]: stored,
/// 64-byte aligned storages, record prefix = the file's stem). Written atomically (temp file +
/// rename).
pub fn save_payload(
    tensors: &BTreeMap<String, Tensor>,
    step: i64,
    dtype: candle_core::DType,
    path: &Path,
) -> Result<()> {
    use candle_core::DType;
    let dtype_name = match dtype {
        DType::F32 => "torch.float32",
        DType::BF16 => "torch.bfloat16",
        DType::F16 => "torch.float16",
        other => {
            return Err(ck_err(
                path,
                format!("cannot save dtype {other:?}; use f32, bf16 or f16"),
            ))
        }
    };
    /// The tensors under `prefix`, named without it, cast to `dtype`.
    fn group<'a>(
        tensors: &'a BTreeMap<String, Tensor>,
        prefix: &str,
        dtype: DType,
    ) -> Result<Vec<(&'a str, PtTensor)>> {
        tensors
            .iter()
            .filter_map(|(k, t)| k.strip_prefix(prefix).map(|name| (name, t)))
            .map(|(name, t)| Ok((name, PtTensor::from_tensor(&t.to_dtype(dtype)?)?)))
            .collect()
    }
    fn as_dict<'a>(g: &'a [(&'a str, PtTensor)]) -> Vec<(&'a str, PtRef<'a>)> {
        g.iter().map(|(n, t)| (*n, PtRef::Tensor(t))).collect()
    }
    let mot = group(tensors, "mot.", dtype)?;
    let proprio = group(tensors, "proprio_encoder.", dtype)?;
    let items = [
        ("mot", PtRef::Dict(as_dict(&mot))),
        ("step", PtRef::Int(step)),
        ("torch_dtype", PtRef::Str(dtype_name)),
        ("proprio_encoder", PtRef::Dict(as_dict(&proprio))),
    ];
    let archive = path
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .unwrap_or("archive");
    crate::util::atomic_write_with(path, |tmp| {
        let file = std::io::BufWriter::new(std::fs::File::create(tmp)?);
        torch_pt::torch_save(file, &items, archive, &torch_pt::random_serialization_id())
            .map(drop)
            .map_err(std::io::Error::other)
    })
    .map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// The video-expert prefix inside the MoT state dict.
pub const VIDEO_PREFIX: &str = "mot.mixtures.video.";

/// Read the Wan2.2 TI2V-5B base DiT (`diffusion_pytorch_model*.safetensors`, diffusers-style
/// shards whose keys are the video-expert keys without `mixtures.video.`) and return its tensors
/// under `mot.mixtures.video.*`. `path` is one shard or a directory (every
/// `diffusion_pytorch_model*.safetensors` in it). Strict against `expected_video` (the
/// `mot.mixtures.video.*` subset of [`FastWamConfig::param_shapes`](super::config::FastWamConfig::param_shapes)).
pub fn read_wan22_video_dit(
    path: &Path,
    expected_video: &BTreeMap<String, Vec<usize>>,
) -> Result<HashMap<String, Tensor>> {
    let files: Vec<std::path::PathBuf> = if path.is_dir() {
        let mut v: Vec<_> = std::fs::read_dir(path)
            .map_err(|source| WamError::Io {
                path: path.display().to_string(),
                source,
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
                n.starts_with("diffusion_pytorch_model") && n.ends_with(".safetensors")
            })
            .collect();
        v.sort();
        v
    } else {
        vec![path.to_path_buf()]
    };
    if files.is_empty() {
        return Err(ck_err(
            path,
            "no diffusion_pytorch_model*.safetensors here; point at the Wan2.2-TI2V-5B folder",
        ));
    }
    let mut out = HashMap::new();
    for f in &files {
        let t = candle_core::safetensors::load(f, &Device::Cpu)
            .map_err(|e| ck_err(f, e.to_string()))?;
        for (k, v) in t {
            if out.insert(format!("{VIDEO_PREFIX}{k}"), v).is_some() {
                return Err(ck_err(f, format!("tensor `{k}` appears in two shards")));
            }
        }
    }
    check_strict(expected_video, &out, &path.display().to_string())?;
    Ok(out)
}
