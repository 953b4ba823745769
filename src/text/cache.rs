//! FastWAM's text-embedding cache (`scripts/precompute_text_embeds.py`): one file per prompt,
//! `sha256(prompt).t5_len{L}.{enc_id}.pt`, holding `{"context": bf16 [L, D], "mask": bool [L]}`
//! with the **raw** encoder output (padded rows not zeroed). We read and write that `.pt`
//! (byte layout of PyTorch's own writer, see [`crate::torch_pt`]) and a safetensors twin with
//! the same base name.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use sha2::{Digest, Sha256};

use super::TextError;
use crate::torch_pt::{
    random_serialization_id, read_pt, torch_save_bytes, write_atomic, PtDType, PtTensor,
};

/// The encoder id FastWAM's dataset hard-codes in cache names (`Wan-AI/Wan2.2-TI2V-5B`).
pub const FASTWAM_ENC_ID: &str = "wan22ti2v5b";

/// `_model_id_to_enc_id`: the model id's last path part, lower-cased, with every character
/// outside `[a-z0-9]` removed (`"textenc"` when nothing is left).
pub fn enc_id_from_model_id(model_id: &str) -> String {
    let base = model_id.rsplit('/').next().unwrap_or(model_id);
    let id: String = base
        .to_lowercase()
        .chars()
        .filter(|c| c.is_ascii_lowercase() || c.is_ascii_digit())
        .collect();
    if id.is_empty() {
        "textenc".into()
    } else {
        id
    }
}

/// Lower-case hex sha256 of the prompt's UTF-8 bytes (the templated, uncleaned prompt).
pub fn prompt_sha256(prompt: &str) -> String {
    let digest = Sha256::digest(prompt.as_bytes());
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// The reference's cache file name: `{sha256}.t5_len{context_len}.{enc_id}.pt`.
pub fn cache_file_name(prompt: &str, context_len: usize, enc_id: &str) -> String {
    format!("{}.t5_len{context_len}.{enc_id}.pt", prompt_sha256(prompt))
}

/// The safetensors twin of a cache file name (`.pt` → `.safetensors`).
pub fn safetensors_name(pt_name: &str) -> String {
    match pt_name.strip_suffix(".pt") {
        Some(base) => format!("{base}.safetensors"),
        None => format!("{pt_name}.safetensors"),
    }
}

/// One cached prompt embedding.
#[derive(Debug, Clone)]
pub struct TextEmbedding {
    /// Raw encoder output (padded rows hold junk), `[L, D]`, bf16 in FastWAM's files.
    pub context: Tensor,
    /// Tokenizer mask, `[L]`, true = token.
    pub mask: Vec<bool>,
}

impl TextEmbedding {
    /// FastWAM's dataset-side post-processing: `context[~mask] = 0` (the DiT then attends to all
    /// `L` rows).
    ///
    /// # Shapes
    /// → `[L, D]`.
    pub fn zeroed_context(&self) -> candle_core::Result<Tensor> {
        let (l, _) = self.context.dims2()?;
        let m: Vec<u32> = self.mask.iter().map(|b| u32::from(*b)).collect();
        let m = Tensor::from_vec(m, (1, l), self.context.device())?;
        super::zero_padded_rows(&self.context.unsqueeze(0)?, &m)?.squeeze(0)
    }

    /// Number of true mask entries.
    pub fn n_valid(&self) -> usize {
        self.mask.iter().filter(|m| **m).count()
    }

    fn check(&self, path: &Path) -> Result<(), TextError> {
        let (l, _) = self.context.dims2().map_err(|_| TextError::Cache {
            path: path.to_path_buf(),
            msg: format!("context must be 2-D [L, D], got {:?}", self.context.dims()),
        })?;
        if l != self.mask.len() {
            return Err(TextError::Cache {
                path: path.to_path_buf(),
                msg: format!("context has {l} rows but mask has {}", self.mask.len()),
            });
        }
        Ok(())
    }
}

fn to_pt(t: &Tensor) -> Result<PtTensor, candle_core::Error> {
    match t.dtype() {
        DType::BF16 | DType::F16 | DType::F32 => PtTensor::from_tensor(t),
        other => candle_core::bail!("cannot cache a {other:?} context (use bf16, f16 or f32)"),
    }
}

fn from_pt(t: &PtTensor, device: &Device) -> Result<Tensor, candle_core::Error> {
    if t.dtype == PtDType::I32 {
        candle_core::bail!("int32 tensors are not supported here");
    }
    t.to_tensor(device)
}

fn tmp_suffix() -> String {
    use rand::Rng;
    let mut rng = rand::thread_rng();
    (0..32)
        .map(|_| char::from(b"0123456789abcdef"[rng.gen_range(0..16)]))
        .collect()
}

/// Read a FastWAM cache `.pt` (`{"context", "mask"}`), views and `BoolStorage` included.
pub fn read_cache_pt(path: &Path, device: &Device) -> Result<TextEmbedding, TextError> {
    let bad = |msg: String| TextError::Cache {
        path: path.to_path_buf(),
        msg,
    };
    let archive = read_pt(path).map_err(bad)?;
    let find = |name: &str| {
        archive
            .tensors
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, t, _)| t)
            .ok_or_else(|| {
                bad(format!(
                    "no {name:?} entry; not a FastWAM text-embedding cache"
                ))
            })
    };
    let ctx = find("context")?;
    let mask = find("mask")?;
    if ctx.shape.len() != 2 {
        return Err(bad(format!("context must be [L, D], got {:?}", ctx.shape)));
    }
    if mask.shape.len() != 1 {
        return Err(bad(format!("mask must be [L], got {:?}", mask.shape)));
    }
    let mask = match mask.dtype {
        PtDType::Bool | PtDType::U8 => mask.data.iter().map(|b| *b != 0).collect(),
        PtDType::I64 => mask
            .data
            .chunks_exact(8)
            .map(|c| c.iter().any(|b| *b != 0))
            .collect(),
        other => return Err(bad(format!("mask has dtype {other:?}, expected bool"))),
    };
    let emb = TextEmbedding {
        context: from_pt(ctx, device).map_err(|e| bad(e.to_string()))?,
        mask,
    };
    emb.check(path)?;
    Ok(emb)
}

/// Write a FastWAM cache `.pt` the reference can `torch.load`: compact tensors (as a CUDA run
/// writes them), through `.{name}.tmp.{hex}` then rename, so the record prefix is
/// `.{name}.tmp` as in the reference's own files.
pub fn write_cache_pt(path: &Path, emb: &TextEmbedding) -> Result<(), TextError> {
    emb.check(path)?;
    let bad = |msg: String| TextError::Cache {
        path: path.to_path_buf(),
        msg,
    };
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| bad("cache path has no UTF-8 file name".into()))?;
    let ctx = to_pt(&emb.context).map_err(|e| bad(e.to_string()))?;
    let mask = PtTensor {
        dtype: PtDType::Bool,
        shape: vec![emb.mask.len()],
        data: emb.mask.iter().map(|b| u8::from(*b)).collect(),
    };
    let prefix = format!(".{name}.tmp");
    let bytes = torch_save_bytes(
        &[("context", &ctx), ("mask", &mask)],
        &prefix,
        &random_serialization_id(),
    )
    .map_err(bad)?;
    write_atomic(path, &format!("{prefix}.{}", tmp_suffix()), &bytes)
        .map_err(|e| bad(format!("cannot write: {e}")))
}

/// Write the safetensors twin: `context` (same dtype) and `mask` (BOOL), plus the prompt and
/// the number of valid tokens in the metadata.
pub fn write_cache_safetensors(
    path: &Path,
    emb: &TextEmbedding,
    prompt: &str,
) -> Result<(), TextError> {
    write_safetensors_with_meta(
        path,
        emb,
        &[
            ("format", "fastwam-text-embedding"),
            ("prompt", prompt),
            ("n_valid", &emb.n_valid().to_string()),
        ],
    )
}

/// `context` + `mask` (BOOL) with the metadata `meta`, written atomically.
pub(crate) fn write_safetensors_with_meta(
    path: &Path,
    emb: &TextEmbedding,
    meta: &[(&str, &str)],
) -> Result<(), TextError> {
    emb.check(path)?;
    let bad = |msg: String| TextError::Cache {
        path: path.to_path_buf(),
        msg,
    };
    let ctx = to_pt(&emb.context).map_err(|e| bad(e.to_string()))?;
    let st_dtype = match ctx.dtype {
        PtDType::BF16 => safetensors::Dtype::BF16,
        PtDType::F16 => safetensors::Dtype::F16,
        _ => safetensors::Dtype::F32,
    };
    let mask: Vec<u8> = emb.mask.iter().map(|b| u8::from(*b)).collect();
    let views = vec![
        (
            "context".to_string(),
            safetensors::tensor::TensorView::new(st_dtype, ctx.shape.clone(), &ctx.data)
                .map_err(|e| bad(e.to_string()))?,
        ),
        (
            "mask".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::BOOL, vec![mask.len()], &mask)
                .map_err(|e| bad(e.to_string()))?,
        ),
    ];
    let meta: std::collections::HashMap<String, String> = meta
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| bad(e.to_string()))?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("cache.safetensors");
    write_atomic(path, &format!(".{name}.tmp.{}", tmp_suffix()), &bytes)
        .map_err(|e| bad(format!("cannot write: {e}")))
}

/// The `format` metadata of a safetensors cache file (`None` when it has none).
pub(crate) fn safetensors_format(path: &Path) -> Result<Option<String>, TextError> {
    let bad = |msg: String| TextError::Cache {
        path: path.to_path_buf(),
        msg,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    Ok(meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("format").cloned()))
}

/// Read the safetensors twin written by [`write_cache_safetensors`].
pub fn read_cache_safetensors(path: &Path, device: &Device) -> Result<TextEmbedding, TextError> {
    let bad = |msg: String| TextError::Cache {
        path: path.to_path_buf(),
        msg,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let ctx = st
        .tensor("context")
        .map_err(|_| bad("no \"context\" tensor".into()))?;
    let mask = st
        .tensor("mask")
        .map_err(|_| bad("no \"mask\" tensor".into()))?;
    let dtype = match ctx.dtype() {
        safetensors::Dtype::BF16 => DType::BF16,
        safetensors::Dtype::F16 => DType::F16,
        safetensors::Dtype::F32 => DType::F32,
        other => return Err(bad(format!("context dtype {other:?} is not a float"))),
    };
    if mask.dtype() != safetensors::Dtype::BOOL && mask.dtype() != safetensors::Dtype::U8 {
        return Err(bad(format!("mask dtype {:?}, expected BOOL", mask.dtype())));
    }
    let emb = TextEmbedding {
        context: Tensor::from_raw_buffer(ctx.data(), dtype, ctx.shape(), device)
            .map_err(|e| bad(e.to_string()))?,
        mask: mask.data().iter().map(|b| *b != 0).collect(),
    };
    emb.check(path)?;
    Ok(emb)
}

/// Paths of one prompt's cache pair in `dir`.
pub fn cache_paths(
    dir: &Path,
    prompt: &str,
    context_len: usize,
    enc_id: &str,
) -> (PathBuf, PathBuf) {
    let pt = cache_file_name(prompt, context_len, enc_id);
    let st = safetensors_name(&pt);
    (dir.join(pt), dir.join(st))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enc_id_like_the_reference() {
        assert_eq!(
            enc_id_from_model_id("Wan-AI/Wan2.2-TI2V-5B"),
            FASTWAM_ENC_ID
        );
        assert_eq!(enc_id_from_model_id("x/__"), "textenc");
        assert_eq!(enc_id_from_model_id("Wan2.1-T2V-1.3B"), "wan21t2v13b");
    }

    #[test]
    fn names_like_the_reference() {
        let p = "A video recorded from a robot's point of view executing the following instruction: turn on the stove";
        assert_eq!(
            cache_file_name(p, 128, FASTWAM_ENC_ID),
            "2fc5af234d41c6a16e1d55152dc1c8fdf5d2cef810b7cacb83a3f95275108bd7.t5_len128.wan22ti2v5b.pt"
        );
        assert_eq!(
            safetensors_name("a.t5_len128.x.pt"),
            "a.t5_len128.x.safetensors"
        );
    }
}
