//! FastWAM checkpoints: the reference's `torch.save` payload (`FastWAM.save_checkpoint`: a dict
//! with `"mot"` = `MoT.state_dict()`, `"proprio_encoder"`, `"step"`, `"torch_dtype"`) and a
//! safetensors form with the same tensors under `mot.<key>` / `proprio_encoder.<key>`.
//!
//! Unlike the reference (`strict=False`), loading is strict: every missing, unexpected or
//! mis-shaped tensor is an error naming it.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use candle_core::pickle::{Object, PthTensors, Stack};
use candle_core::{Device, Tensor};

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

/// Compare tensors against the expected key → shape list; every difference is one line of the
/// error (missing, unexpected, mis-shaped).
pub fn check_strict(
    expected: &BTreeMap<String, Vec<usize>>,
    got: &HashMap<String, Tensor>,
    source: &str,
) -> Result<()> {
    let mut lines = vec![];
    for (k, shape) in expected {
        match got.get(k) {
            None => lines.push(format!("  missing: {k} {shape:?}")),
            Some(t) if t.dims() != shape.as_slice() => lines.push(format!(
                "  mis-shaped: {k} is {:?}, the config expects {shape:?}",
                t.dims()
            )),
            _ => {}
        }
    }
    let mut unexpected: Vec<&String> = got.keys().filter(|k| !expected.contains_key(*k)).collect();
    unexpected.sort();
    for k in unexpected {
        lines.push(format!("  unexpected: {k} {:?}", got[k].dims()));
    }
    if lines.is_empty() {
        return Ok(());
    }
    lines.push(
        "  (check that the model config matches the checkpoint: widths, heads, head dim, layers)"
            .into(),
    );
    Err(WamError::CheckpointMismatch {
        path: source.to_string(),
        details: lines.join("\n"),
    })
}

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

/// Read the reference's `.pt` payload.
pub fn read_payload(path: &Path) -> Result<Checkpoint> {
    let (step, torch_dtype, top_keys) = read_payload_scalars(path)?;
    for need in ["mot", "proprio_encoder"] {
        if !top_keys.iter().any(|k| k == need) {
            return Err(ck_err(
                path,
                format!(
                    "payload has no `{need}` entry (keys: {top_keys:?}); expected FastWAM.save_checkpoint's dict"
                ),
            ));
        }
    }
    let mut tensors = HashMap::new();
    for (key, prefix) in [("mot", "mot."), ("proprio_encoder", "proprio_encoder.")] {
        let pth = PthTensors::new(path, Some(key)).map_err(|e| ck_err(path, e.to_string()))?;
        let mut names: Vec<String> = pth.tensor_infos().keys().cloned().collect();
        names.sort();
        for name in names {
            let t = pth
                .get(&name)
                .map_err(|e| ck_err(path, format!("{key}.{name}: {e}")))?
                .ok_or_else(|| ck_err(path, format!("{key}.{name}: unreadable")))?;
            tensors.insert(format!("{prefix}{name}"), t);
        }
    }
    Ok(Checkpoint {
        tensors,
        step,
        torch_dtype,
    })
}

/// `(step, torch_dtype, top-level keys)` from the payload's `data.pkl`.
fn read_payload_scalars(path: &Path) -> Result<(Option<i64>, Option<String>, Vec<String>)> {
    let file = std::fs::File::open(path).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| ck_err(path, format!("not a torch zip archive: {e}")))?;
    let name = zip
        .file_names()
        .filter_map(|f| f.ok().map(|f| f.into_owned()))
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| ck_err(path, "no data.pkl in the archive"))?;
    let mut buf = vec![];
    zip.by_name(&name)
        .map_err(|e| ck_err(path, e.to_string()))?
        .read_to_end(&mut buf)
        .map_err(|e| ck_err(path, e.to_string()))?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut std::io::BufReader::new(buf.as_slice()))
        .map_err(|e| ck_err(path, format!("pickle: {e}")))?;
    let obj = stack.finalize().map_err(|e| ck_err(path, e.to_string()))?;
    let Object::Dict(kv) = obj else {
        return Err(ck_err(path, "payload is not a dict"));
    };
    let (mut step, mut dtype, mut keys) = (None, None, vec![]);
    for (k, v) in kv {
        let Object::Unicode(k) = k else { continue };
        match (k.as_str(), v) {
            ("step", Object::Int(i)) => step = Some(i as i64),
            ("step", Object::Long(i)) => step = Some(i),
            ("torch_dtype", Object::Unicode(s)) => dtype = Some(s),
            _ => {}
        }
        keys.push(k);
    }
    Ok((step, dtype, keys))
}

/// Write the tensors as safetensors under the reference's keys (`mot.<MoT key>`,
/// `proprio_encoder.<key>`), written atomically (temp file + rename).
pub fn save_safetensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    let map: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    candle_core::safetensors::save(&map, &tmp).map_err(|e| ck_err(path, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })
}
