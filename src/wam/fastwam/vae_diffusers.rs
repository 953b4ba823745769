//! The Wan2.2 VAE encoder ([`WanVaeEncoder`]) from a **diffusers** `AutoencoderKLWan` folder
//! (`config.json` + `diffusion_pytorch_model.safetensors`, or its sharded index), the layout
//! LingBot-VA ships (`shared/lingbotva/ARCHITECTURE.md` §11). It is the same network as Wan's
//! `Wan2.2_VAE.pth` under other key names; [`wan_to_diffusers`] maps one to the other:
//!
//! | Wan (`model.` prefix) | diffusers |
//! |---|---|
//! | `encoder.conv1` | `encoder.conv_in` |
//! | `encoder.downsamples.{s}.downsamples.{j}` (j < num_res_blocks) | `encoder.down_blocks.{s}.resnets.{j}` |
//! | `encoder.downsamples.{s}.downsamples.{num_res_blocks}` | `encoder.down_blocks.{s}.downsampler` |
//! | `… residual.0` / `.2` / `.3` / `.6`, `shortcut` | `… norm1` / `conv1` / `norm2` / `conv2`, `conv_shortcut` |
//! | `encoder.middle.0` / `.1` / `.2` | `encoder.mid_block.resnets.0` / `attentions.0` / `resnets.1` |
//! | `encoder.head.0` / `.2` | `encoder.norm_out` / `conv_out` |
//! | `conv1` | `quant_conv` |
//!
//! The resample (`resample.1`, `time_conv`) and attention (`norm`, `to_qkv`, `proj`) leaves keep
//! their names. Decoder tensors (`decoder.*`, `post_quant_conv.*`) are ignored.
//!
//! `config.json` ↔ [`VaeConfig`]: `base_dim` → `dim`, and `z_dim`, `dim_mult`,
//! `num_res_blocks`, `temperal_downsample` by name. `latents_mean` / `latents_std` replace
//! Wan's constants ([`WanVaeEncoder::with_latent_stats`]). The other keys are checked:
//! `is_residual` must be true (Wan2.2), `patch_size` 2, `in_channels` 12 (3 colours · 2², the
//! patchified input, as diffusers 0.36 reads it), `attn_scales` empty, `scale_factor_spatial`
//! and `scale_factor_temporal` (when not null) equal to what the stages give.
//! `decoder_base_dim`, `out_channels` (decoder only) and `dropout` (inactive in inference) are
//! accepted and ignored, as are `_class_name` (which must be `AutoencoderKLWan`),
//! `_diffusers_version` and `_name_or_path`. Any other key is an error.
//!
//! Encoding: LingBot-VA's server streams frame 0, then chunks of frames, through the encoder
//! with the causal feature cache carried across calls (`WanVAEStreamingWrapper`). That equals
//! one causal pass over the whole clip, which is what [`WanVaeEncoder::encode`] computes; the
//! `vae_encode` fixture (frame 0, then 8 frames) agrees with it (`tests/lingbotva_vae.rs`), and
//! the reference's own stream-vs-one-shot gap is 1.2e-7.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde_json::Value;

use super::vae::{VaeConfig, WanVaeEncoder};
use crate::wam::{Result, WamError};

/// The config file of a diffusers VAE folder.
pub const CONFIG_FILE: &str = "config.json";
/// The single weights file of a diffusers VAE folder.
pub const WEIGHTS_FILE: &str = crate::wam::diffusers::WEIGHTS;
/// The index of a sharded diffusers VAE folder.
pub const WEIGHTS_INDEX_FILE: &str = crate::wam::diffusers::INDEX;

/// A diffusers `AutoencoderKLWan` `config.json`, as far as the encoder reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct DiffusersWanVaeConfig {
    /// The encoder architecture.
    pub vae: VaeConfig,
    /// `latents_mean` (z values).
    pub latents_mean: Vec<f32>,
    /// `latents_std` (z values).
    pub latents_std: Vec<f32>,
}

/// Keys the encoder does not read: decoder-only, inference-inactive, or metadata.
const IGNORED_KEYS: &[&str] = &[
    "_diffusers_version",
    "_name_or_path",
    "decoder_base_dim",
    "out_channels",
    "dropout",
];

fn cfg_err(source: &str, msg: String) -> WamError {
    WamError::Config(format!("{source}: {msg}"))
}

impl DiffusersWanVaeConfig {
    /// Read `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let source = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| cfg_err(&source, format!("cannot read: {e}")))?;
        let v: Value =
            serde_json::from_str(&text).map_err(|e| cfg_err(&source, format!("not JSON: {e}")))?;
        Self::from_json(&v, &source)
    }

    /// Parse a config object; every key is either read, checked or listed as ignored, and any
    /// other key, missing required key or unsupported value is an error naming it.
    pub fn from_json(v: &Value, source: &str) -> Result<Self> {
        let obj = v
            .as_object()
            .ok_or_else(|| cfg_err(source, "the VAE config is not a JSON object".into()))?;
        let known = [
            "_class_name",
            "base_dim",
            "z_dim",
            "dim_mult",
            "num_res_blocks",
            "temperal_downsample",
            "attn_scales",
            "latents_mean",
            "latents_std",
            "is_residual",
            "in_channels",
            "patch_size",
            "scale_factor_spatial",
            "scale_factor_temporal",
        ];
        let mut unknown: Vec<&String> = obj
            .keys()
            .filter(|k| !known.contains(&k.as_str()) && !IGNORED_KEYS.contains(&k.as_str()))
            .collect();
        unknown.sort();
        if !unknown.is_empty() {
            return Err(cfg_err(
                source,
                format!(
                    "key(s) {} have no counterpart in the Wan2.2 VAE encoder",
                    unknown
                        .iter()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
        let bad = |k: &str, want: &str| {
            cfg_err(
                source,
                format!(
                    "`{k}` is {}; expected {want}",
                    obj.get(k).unwrap_or(&Value::Null)
                ),
            )
        };
        // Required where diffusers' default is the Wan2.1 VAE's.
        let required = |k: &str| -> Result<&Value> {
            obj.get(k).ok_or_else(|| {
                cfg_err(
                    source,
                    format!(
                        "`{k}` missing (diffusers' default is the Wan2.1 VAE's; a Wan2.2 \
                         config.json names it)"
                    ),
                )
            })
        };
        let uint = |k: &str, v: &Value| -> Result<usize> {
            v.as_u64()
                .filter(|&n| n > 0)
                .map(|n| n as usize)
                .ok_or_else(|| bad(k, "a positive integer"))
        };
        if let Some(c) = obj.get("_class_name") {
            if c.as_str() != Some("AutoencoderKLWan") {
                return Err(bad("_class_name", "\"AutoencoderKLWan\""));
            }
        }
        let dim = uint("base_dim", required("base_dim")?)?;
        let z_dim = uint("z_dim", required("z_dim")?)?;
        let dim_mult: Vec<usize> = match obj.get("dim_mult") {
            None => vec![1, 2, 4, 4],
            Some(v) => v
                .as_array()
                .filter(|a| !a.is_empty())
                .and_then(|a| {
                    a.iter()
                        .map(|x| x.as_u64().filter(|&n| n > 0).map(|n| n as usize))
                        .collect()
                })
                .ok_or_else(|| bad("dim_mult", "a non-empty list of positive integers"))?,
        };
        let num_res_blocks = match obj.get("num_res_blocks") {
            None => 2,
            Some(v) => uint("num_res_blocks", v)?,
        };
        let temperal_downsample: Vec<bool> = match obj.get("temperal_downsample") {
            None => vec![false, true, true],
            Some(v) => v
                .as_array()
                .and_then(|a| a.iter().map(|x| x.as_bool()).collect())
                .ok_or_else(|| bad("temperal_downsample", "a list of booleans"))?,
        };
        if temperal_downsample.len() + 1 != dim_mult.len() {
            return Err(bad(
                "temperal_downsample",
                &format!(
                    "{} booleans (one per stage but the last)",
                    dim_mult.len() - 1
                ),
            ));
        }
        if let Some(v) = obj.get("attn_scales") {
            if v.as_array().map(|a| !a.is_empty()).unwrap_or(true) {
                return Err(bad(
                    "attn_scales",
                    "[] (the Wan2.2 encoder has no attention in its down stages)",
                ));
            }
        }
        if required("is_residual")?.as_bool() != Some(true) {
            return Err(bad(
                "is_residual",
                "true (the Wan2.2 VAE; the Wan2.1 VAE is not supported)",
            ));
        }
        if required("patch_size")?.as_u64() != Some(2) {
            return Err(bad("patch_size", "2"));
        }
        if required("in_channels")?.as_u64() != Some(12) {
            return Err(bad(
                "in_channels",
                "12 (3 colours × patch 2², the patchified encoder input)",
            ));
        }
        let n = dim_mult.len();
        let spatial = 2usize << (n - 1);
        let temporal = 1usize << temperal_downsample.iter().filter(|&&t| t).count();
        for (k, want) in [
            ("scale_factor_spatial", spatial),
            ("scale_factor_temporal", temporal),
        ] {
            match obj.get(k) {
                None | Some(Value::Null) => {}
                Some(v) if v.as_u64() == Some(want as u64) => {}
                Some(_) => {
                    return Err(bad(
                        k,
                        &format!("{want} (what dim_mult and temperal_downsample give)"),
                    ))
                }
            }
        }
        let vec_f32 = |k: &str| -> Result<Vec<f32>> {
            let v: Option<Vec<f32>> = required(k)?
                .as_array()
                .and_then(|a| a.iter().map(|x| x.as_f64().map(|f| f as f32)).collect());
            match v {
                Some(v) if v.len() == z_dim => Ok(v),
                _ => Err(bad(k, &format!("a list of z_dim = {z_dim} numbers"))),
            }
        };
        let latents_mean = vec_f32("latents_mean")?;
        let latents_std = vec_f32("latents_std")?;
        if let Some(i) = latents_std
            .iter()
            .position(|s| !(*s > 0.0 && s.is_finite()))
        {
            return Err(cfg_err(
                source,
                format!(
                    "`latents_std`[{i}] is {}; it must be positive",
                    latents_std[i]
                ),
            ));
        }
        let dims: Vec<usize> = std::iter::once(dim)
            .chain(dim_mult.iter().map(|m| m * dim))
            .collect();
        for s in 0..n {
            let f = if s + 1 < n {
                4 * if temperal_downsample[s] { 2 } else { 1 }
            } else {
                1
            };
            if !(dims[s] * f).is_multiple_of(dims[s + 1]) {
                return Err(bad(
                    "dim_mult",
                    &format!(
                        "widths whose residual shortcut of stage {s} ({} → {} channels) groups evenly",
                        dims[s],
                        dims[s + 1]
                    ),
                ));
            }
        }
        Ok(Self {
            vae: VaeConfig {
                dim,
                z_dim,
                dim_mult,
                num_res_blocks,
                temperal_downsample,
            },
            latents_mean,
            latents_std,
        })
    }
}

/// The diffusers name of a Wan encoder key (`model.`-prefixed, as [`VaeConfig::param_shapes`]
/// names it), or `None` for a key outside the encoder + `conv1`.
pub fn wan_to_diffusers(wan: &str, num_res_blocks: usize) -> Option<String> {
    let k = wan.strip_prefix("model.")?;
    if let Some(rest) = k.strip_prefix("conv1.") {
        return Some(format!("quant_conv.{rest}"));
    }
    let e = k.strip_prefix("encoder.")?;
    // A residual block's tail: residual.{0,2,3,6}.* / shortcut.*
    let res = |tail: &str| -> Option<String> {
        let (head, leaf) = match tail.strip_prefix("residual.") {
            Some(r) => {
                let (i, leaf) = r.split_once('.')?;
                let head = match i {
                    "0" => "norm1",
                    "2" => "conv1",
                    "3" => "norm2",
                    "6" => "conv2",
                    _ => return None,
                };
                (head, leaf)
            }
            None => ("conv_shortcut", tail.strip_prefix("shortcut.")?),
        };
        Some(format!("{head}.{leaf}"))
    };
    let body = if let Some(rest) = e.strip_prefix("conv1.") {
        format!("conv_in.{rest}")
    } else if let Some(rest) = e.strip_prefix("head.0.") {
        format!("norm_out.{rest}")
    } else if let Some(rest) = e.strip_prefix("head.2.") {
        format!("conv_out.{rest}")
    } else if let Some(rest) = e.strip_prefix("middle.") {
        let (i, tail) = rest.split_once('.')?;
        match i {
            "0" => format!("mid_block.resnets.0.{}", res(tail)?),
            "1" => {
                let leaf = ["norm.", "to_qkv.", "proj."]
                    .iter()
                    .any(|p| tail.starts_with(p))
                    .then_some(tail)?;
                format!("mid_block.attentions.0.{leaf}")
            }
            "2" => format!("mid_block.resnets.1.{}", res(tail)?),
            _ => return None,
        }
    } else if let Some(rest) = e.strip_prefix("downsamples.") {
        let (s, rest) = rest.split_once('.')?;
        let s: usize = s.parse().ok()?;
        let (j, tail) = rest.strip_prefix("downsamples.")?.split_once('.')?;
        let j: usize = j.parse().ok()?;
        if j < num_res_blocks {
            format!("down_blocks.{s}.resnets.{j}.{}", res(tail)?)
        } else if j == num_res_blocks
            && (tail.starts_with("resample.1.") || tail.starts_with("time_conv."))
        {
            format!("down_blocks.{s}.downsampler.{tail}")
        } else {
            return None;
        }
    } else {
        return None;
    };
    Some(format!("encoder.{body}"))
}

/// diffusers key → Wan key for every encoder + `quant_conv` tensor of `cfg`. Errors when the
/// map is not a bijection (a Wan key without a diffusers name, or two with the same one).
pub fn diffusers_key_map(cfg: &VaeConfig) -> Result<BTreeMap<String, String>> {
    let mut m = BTreeMap::new();
    for k in cfg.param_shapes().into_keys() {
        let d = wan_to_diffusers(&k, cfg.num_res_blocks)
            .ok_or_else(|| WamError::Config(format!("Wan VAE key {k} has no diffusers name")))?;
        if let Some(prev) = m.insert(d.clone(), k.clone()) {
            return Err(WamError::Config(format!(
                "Wan VAE keys {prev} and {k} both map to diffusers {d}"
            )));
        }
    }
    Ok(m)
}

/// Every encoder + `quant_conv` key of `cfg` under its diffusers name, with its shape.
pub fn diffusers_param_shapes(cfg: &VaeConfig) -> Result<BTreeMap<String, Vec<usize>>> {
    let wan = cfg.param_shapes();
    Ok(diffusers_key_map(cfg)?
        .into_iter()
        .map(|(d, w)| (d, wan[&w].clone()))
        .collect())
}

/// Keys of the VAE file the encoder does not use.
fn is_decoder_key(k: &str) -> bool {
    k.starts_with("decoder.") || k.starts_with("post_quant_conv.")
}

/// Strict check under diffusers names: every missing or mis-shaped encoder tensor and every
/// unexpected non-decoder tensor is one line of a [`WamError::CheckpointMismatch`].
fn check_shapes(
    expected: &BTreeMap<String, Vec<usize>>,
    got: &BTreeMap<String, Vec<usize>>,
    source: &str,
) -> Result<()> {
    let mut lines = vec![];
    for (k, shape) in expected {
        match got.get(k) {
            None => lines.push(format!("  missing: {k} {shape:?}")),
            Some(s) if s != shape => lines.push(format!(
                "  mis-shaped: {k} is {s:?}, the config expects {shape:?}"
            )),
            _ => {}
        }
    }
    for (k, s) in got {
        if !expected.contains_key(k) && !is_decoder_key(k) {
            lines.push(format!("  unexpected: {k} {s:?}"));
        }
    }
    if lines.is_empty() {
        return Ok(());
    }
    lines.push(
        "  (check that config.json matches the weights: base_dim, z_dim, dim_mult, \
         num_res_blocks, temperal_downsample)"
            .into(),
    );
    Err(WamError::CheckpointMismatch {
        path: source.to_string(),
        details: lines.join("\n"),
    })
}

/// The safetensors files of a diffusers VAE folder (single file or sharded index).
fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    crate::wam::diffusers::weight_files(dir, "a diffusers VAE folder")
}

impl WanVaeEncoder {
    /// Load a diffusers `AutoencoderKLWan` folder: `config.json` (architecture and
    /// `latents_mean` / `latents_std`) + `diffusion_pytorch_model.safetensors` or the shards
    /// of its index. Only the encoder and `quant_conv` are read from disk; the key check is
    /// strict under diffusers names ([`Self::from_diffusers_tensors`]). The encoder computes
    /// in f32, the only supported `dtype`.
    pub fn from_diffusers_dir(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        check_dtype(dtype)?;
        let cfg = DiffusersWanVaeConfig::from_file(&dir.join(CONFIG_FILE))?;
        let files = weight_files(dir)?;
        let source = if files.len() == 1 {
            files[0].display().to_string()
        } else {
            dir.join(WEIGHTS_INDEX_FILE).display().to_string()
        };
        let st = crate::text::streamed::StreamedSafetensors::open(&files).map_err(|msg| {
            WamError::Checkpoint {
                path: source.clone(),
                msg,
            }
        })?;
        let shapes: BTreeMap<String, Vec<usize>> =
            st.shapes().map(|(k, s)| (k.clone(), s.clone())).collect();
        let expected = diffusers_param_shapes(&cfg.vae)?;
        check_shapes(&expected, &shapes, &source)?;
        use candle_nn::var_builder::SimpleBackend;
        let mut map = HashMap::new();
        for k in expected.keys() {
            let t = st.get_unchecked(k, DType::F32, &Device::Cpu).map_err(|e| {
                WamError::Checkpoint {
                    path: source.clone(),
                    msg: format!("{k}: {e}"),
                }
            })?;
            map.insert(k.clone(), t);
        }
        Self::from_diffusers_tensors(&cfg, map, &source, device)
    }

    /// Build from tensors under diffusers names. Strict: every missing or mis-shaped encoder /
    /// `quant_conv` tensor and every key that is neither that nor decoder (`decoder.*`,
    /// `post_quant_conv.*`, ignored) is one line of a [`WamError::CheckpointMismatch`] naming
    /// `source`. The latent statistics are the config's.
    pub fn from_diffusers_tensors(
        cfg: &DiffusersWanVaeConfig,
        tensors: HashMap<String, Tensor>,
        source: &str,
        device: &Device,
    ) -> Result<Self> {
        let expected = diffusers_param_shapes(&cfg.vae)?;
        let shapes: BTreeMap<String, Vec<usize>> = tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        check_shapes(&expected, &shapes, source)?;
        let map = diffusers_key_map(&cfg.vae)?;
        let wan: HashMap<String, Tensor> = tensors
            .into_iter()
            .filter_map(|(k, t)| map.get(&k).map(|w| (w.clone(), t)))
            .collect();
        WanVaeEncoder::from_tensors(&cfg.vae, wan, source, device)?
            .with_latent_stats(&cfg.latents_mean, &cfg.latents_std)
    }
}

fn check_dtype(dtype: DType) -> Result<()> {
    if dtype != DType::F32 {
        return Err(WamError::Input(format!(
            "Wan2.2 VAE encoder dtype {dtype:?}: it computes in f32 (use f32)"
        )));
    }
    Ok(())
}
