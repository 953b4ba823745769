//! Finding, checking and opening umT5 / T5 v1.1 encoder weights: Wan/FastWAM key names
//! (`models_t5_umt5-xxl-enc-bf16.{pth,safetensors}`) or transformers' `UMT5EncoderModel` /
//! `T5EncoderModel` names (one `model.safetensors`, or shards listed by
//! `model.safetensors.index.json` as in LTX-Video's `text_encoder/`).
//!
//! Loading is strict, as Wan's `load_state_dict(strict=True)`: every missing, unexpected and
//! mis-shaped tensor is named in one error before any weight is read. The one exception: in a
//! full transformers T5 checkpoint (`T5ForConditionalGeneration`), the `decoder.*` and
//! `lm_head.weight` tensors are ignored (listed by [`Umt5Weights::ignored`]), since only the
//! encoder is built.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use super::streamed::StreamedSafetensors;
use super::{TextError, Umt5Config, Umt5Encoder};

/// The two key layouts a umT5 encoder checkpoint comes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyLayout {
    /// Wan / FastWAM / DiffSynth: `token_embedding.weight`, `blocks.{i}.attn.q.weight`, ...
    Wan,
    /// transformers `UMT5EncoderModel`: `shared.weight`, `encoder.block.{i}.layer.0...`.
    Transformers,
}

/// File format of a weights file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// `.safetensors` (one file or several shards).
    Safetensors,
    /// `torch.save` state dict (`.pth` / `.pt` / `.bin`).
    Pth,
}

/// Wan names of every tensor the encoder needs, with their shapes, in checkpoint order.
pub fn expected_tensors(cfg: &Umt5Config) -> Vec<(String, Vec<usize>)> {
    let mut out = vec![(
        "token_embedding.weight".to_string(),
        vec![cfg.vocab, cfg.dim],
    )];
    if cfg.shared_pos {
        out.push((
            "pos_embedding.embedding.weight".to_string(),
            vec![cfg.num_buckets, cfg.num_heads],
        ));
    }
    for i in 0..cfg.num_layers {
        let p = format!("blocks.{i}");
        out.push((format!("{p}.norm1.weight"), vec![cfg.dim]));
        for n in ["q", "k", "v"] {
            out.push((format!("{p}.attn.{n}.weight"), vec![cfg.dim_attn, cfg.dim]));
        }
        out.push((format!("{p}.attn.o.weight"), vec![cfg.dim, cfg.dim_attn]));
        out.push((format!("{p}.norm2.weight"), vec![cfg.dim]));
        out.push((format!("{p}.ffn.gate.0.weight"), vec![cfg.dim_ffn, cfg.dim]));
        out.push((format!("{p}.ffn.fc1.weight"), vec![cfg.dim_ffn, cfg.dim]));
        out.push((format!("{p}.ffn.fc2.weight"), vec![cfg.dim, cfg.dim_ffn]));
        if !cfg.shared_pos {
            out.push((
                format!("{p}.pos_embedding.embedding.weight"),
                vec![cfg.num_buckets, cfg.num_heads],
            ));
        }
    }
    out.push(("norm.weight".to_string(), vec![cfg.dim]));
    out
}

/// transformers names (`T5EncoderModel` / `UMT5EncoderModel`) of every tensor the encoder
/// needs, with their shapes, as `model.state_dict()` lists them (`shared.weight` first, then
/// `encoder.embed_tokens.weight`, tied to it, then the blocks and the final norm).
pub fn expected_hf_tensors(cfg: &Umt5Config) -> Vec<(String, Vec<usize>)> {
    let mut out = vec![
        ("shared.weight".to_string(), vec![cfg.vocab, cfg.dim]),
        (
            "encoder.embed_tokens.weight".to_string(),
            vec![cfg.vocab, cfg.dim],
        ),
    ];
    for i in 0..cfg.num_layers {
        let p = format!("encoder.block.{i}.layer");
        for n in ["q", "k", "v"] {
            out.push((
                format!("{p}.0.SelfAttention.{n}.weight"),
                vec![cfg.dim_attn, cfg.dim],
            ));
        }
        out.push((
            format!("{p}.0.SelfAttention.o.weight"),
            vec![cfg.dim, cfg.dim_attn],
        ));
        if i == 0 || !cfg.shared_pos {
            out.push((
                format!("{p}.0.SelfAttention.relative_attention_bias.weight"),
                vec![cfg.num_buckets, cfg.num_heads],
            ));
        }
        out.push((format!("{p}.0.layer_norm.weight"), vec![cfg.dim]));
        out.push((
            format!("{p}.1.DenseReluDense.wi_0.weight"),
            vec![cfg.dim_ffn, cfg.dim],
        ));
        out.push((
            format!("{p}.1.DenseReluDense.wi_1.weight"),
            vec![cfg.dim_ffn, cfg.dim],
        ));
        out.push((
            format!("{p}.1.DenseReluDense.wo.weight"),
            vec![cfg.dim, cfg.dim_ffn],
        ));
        out.push((format!("{p}.1.layer_norm.weight"), vec![cfg.dim]));
    }
    out.push(("encoder.final_layer_norm.weight".to_string(), vec![cfg.dim]));
    out
}

/// Whether a transformers key belongs to the parts of a full T5 checkpoint the encoder does not
/// build (`decoder.*`, `lm_head.weight`).
fn is_decoder_key(name: &str) -> bool {
    name.starts_with("decoder.") || name == "lm_head.weight"
}

/// transformers name of a Wan key (ARCHITECTURE §2's table); `None` for a name outside it.
/// A shared bias (`pos_embedding.embedding.weight`) is block 0's table in transformers' T5.
pub fn wan_to_hf(name: &str) -> Option<String> {
    match name {
        "token_embedding.weight" => return Some("shared.weight".into()),
        "pos_embedding.embedding.weight" => {
            return Some(
                "encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight".into(),
            )
        }
        "norm.weight" => return Some("encoder.final_layer_norm.weight".into()),
        _ => {}
    }
    let rest = name.strip_prefix("blocks.")?;
    let (i, tail) = rest.split_once('.')?;
    let i: usize = i.parse().ok()?;
    let p = format!("encoder.block.{i}.layer");
    let hf = match tail {
        "norm1.weight" => format!("{p}.0.layer_norm.weight"),
        "attn.q.weight" => format!("{p}.0.SelfAttention.q.weight"),
        "attn.k.weight" => format!("{p}.0.SelfAttention.k.weight"),
        "attn.v.weight" => format!("{p}.0.SelfAttention.v.weight"),
        "attn.o.weight" => format!("{p}.0.SelfAttention.o.weight"),
        "pos_embedding.embedding.weight" => {
            format!("{p}.0.SelfAttention.relative_attention_bias.weight")
        }
        "norm2.weight" => format!("{p}.1.layer_norm.weight"),
        "ffn.gate.0.weight" => format!("{p}.1.DenseReluDense.wi_0.weight"),
        "ffn.fc1.weight" => format!("{p}.1.DenseReluDense.wi_1.weight"),
        "ffn.fc2.weight" => format!("{p}.1.DenseReluDense.wo.weight"),
        _ => return None,
    };
    Some(hf)
}

/// Wan name of a transformers key; `encoder.embed_tokens.weight` (tied to `shared.weight`)
/// maps to `token_embedding.weight` too.
pub fn hf_to_wan(name: &str) -> Option<String> {
    match name {
        "shared.weight" | "encoder.embed_tokens.weight" => {
            return Some("token_embedding.weight".into())
        }
        "encoder.final_layer_norm.weight" => return Some("norm.weight".into()),
        _ => {}
    }
    let rest = name.strip_prefix("encoder.block.")?;
    let (i, tail) = rest.split_once('.')?;
    let i: usize = i.parse().ok()?;
    let wan_tail = match tail {
        "layer.0.layer_norm.weight" => "norm1.weight",
        "layer.0.SelfAttention.q.weight" => "attn.q.weight",
        "layer.0.SelfAttention.k.weight" => "attn.k.weight",
        "layer.0.SelfAttention.v.weight" => "attn.v.weight",
        "layer.0.SelfAttention.o.weight" => "attn.o.weight",
        "layer.0.SelfAttention.relative_attention_bias.weight" => "pos_embedding.embedding.weight",
        "layer.1.layer_norm.weight" => "norm2.weight",
        "layer.1.DenseReluDense.wi_0.weight" => "ffn.gate.0.weight",
        "layer.1.DenseReluDense.wi_1.weight" => "ffn.fc1.weight",
        "layer.1.DenseReluDense.wo.weight" => "ffn.fc2.weight",
        _ => return None,
    };
    Some(format!("blocks.{i}.{wan_tail}"))
}

/// Weights found on disk and checked against a config: ready to build a [`Umt5Encoder`].
#[derive(Debug, Clone)]
pub struct Umt5Weights {
    files: Vec<PathBuf>,
    format: WeightFormat,
    layout: KeyLayout,
    /// Wan name → name in the file.
    names: HashMap<String, String>,
    /// Decoder / LM-head tensors of a full T5 checkpoint, skipped.
    ignored: Vec<String>,
    cfg: Umt5Config,
}

/// File names of the encoder inside a Wan / FastWAM model folder, tried first.
pub const WAN_FILE_NAMES: [&str; 2] = [
    "models_t5_umt5-xxl-enc-bf16.safetensors",
    "models_t5_umt5-xxl-enc-bf16.pth",
];

impl Umt5Weights {
    /// Open the weights at `path`: a weights file, or a folder holding Wan's
    /// `models_t5_umt5-xxl-enc-bf16.{safetensors,pth}`, or a transformers folder
    /// (`model.safetensors`, or the shards `model.safetensors.index.json` lists, optional
    /// `config.json`), e.g. LTX-Video's `text_encoder/`.
    ///
    /// The config is inferred from the tensor shapes; when the folder's `config.json` is a umT5
    /// or T5 config (transformers' `model_type` "umt5" / "t5", or Wan's form), it must agree
    /// with them.
    pub fn open(path: &Path) -> Result<Self, TextError> {
        let (files, declared) = if path.is_file() {
            (vec![path.to_path_buf()], None)
        } else if path.is_dir() {
            (find_weight_files(path)?, read_declared_config(path)?)
        } else {
            return Err(TextError::NotFound {
                what: "text-encoder weights".into(),
                path: path.to_path_buf(),
                hint: "pass a folder or a .safetensors/.pth file".into(),
            });
        };
        Self::from_files(&files, declared.as_ref())
    }

    /// Check `files` (one format) against `declared` or, without it, the config inferred from
    /// their shapes.
    pub fn from_files(files: &[PathBuf], declared: Option<&Umt5Config>) -> Result<Self, TextError> {
        let first = files.first().ok_or_else(|| TextError::Weights {
            path: PathBuf::new(),
            msg: "no weight files given".into(),
        })?;
        let format = weight_format(first)?;
        let shapes = list_tensors(files, format)?;
        let shown = files
            .iter()
            .map(|f| f.display().to_string())
            .collect::<Vec<_>>()
            .join(", ");
        let is_hf = shapes
            .keys()
            .any(|k| k == "shared.weight" || k.starts_with("encoder."));
        let layout = if is_hf {
            KeyLayout::Transformers
        } else {
            KeyLayout::Wan
        };
        // File name → Wan name, keeping names that are not encoder tensors as "unexpected".
        let mut wan_shapes: BTreeMap<String, (String, Vec<usize>)> = BTreeMap::new();
        let mut unexpected = Vec::new();
        let mut ignored = Vec::new();
        for (file_name, shape) in &shapes {
            if layout == KeyLayout::Transformers && is_decoder_key(file_name) {
                ignored.push(file_name.clone());
                continue;
            }
            let wan = match layout {
                KeyLayout::Wan => Some(file_name.clone()),
                KeyLayout::Transformers => hf_to_wan(file_name),
            };
            match wan {
                Some(w) => {
                    if let Some((other, other_shape)) = wan_shapes.get(&w) {
                        // `shared.weight` and the tied `encoder.embed_tokens.weight`.
                        if other_shape != shape {
                            unexpected.push(format!(
                                "{file_name} {shape:?} (tied to {other} {other_shape:?} but shaped differently)"
                            ));
                        }
                        if file_name != "shared.weight" {
                            continue;
                        }
                    }
                    wan_shapes.insert(w, (file_name.clone(), shape.clone()));
                }
                None => unexpected.push(format!("{file_name} {shape:?}")),
            }
        }
        // transformers' T5 keeps one bias, in block 0, shared by every block (Wan's
        // shared_pos); umT5 has one per block.
        let bias0 = "blocks.0.pos_embedding.embedding.weight";
        // A declared config decides; without one, block 0 alone holding a table says T5.
        let shared = match declared {
            Some(c) => c.shared_pos,
            None => {
                wan_shapes.contains_key("blocks.1.norm1.weight")
                    && !wan_shapes.contains_key("blocks.1.pos_embedding.embedding.weight")
            }
        };
        if layout == KeyLayout::Transformers && wan_shapes.contains_key(bias0) && shared {
            if let Some(v) = wan_shapes.remove(bias0) {
                wan_shapes.insert("pos_embedding.embedding.weight".into(), v);
            }
        }
        let cfg = match declared {
            Some(c) => c.clone(),
            None => infer_config(&wan_shapes).map_err(|msg| TextError::Weights {
                path: first.clone(),
                msg,
            })?,
        };
        let expected = expected_tensors(&cfg);
        let mut missing = Vec::new();
        let mut misshaped = Vec::new();
        let mut names = HashMap::new();
        for (wan, shape) in &expected {
            let shown_name = match layout {
                KeyLayout::Wan => wan.clone(),
                KeyLayout::Transformers => wan_to_hf(wan).unwrap_or_else(|| wan.clone()),
            };
            match wan_shapes.get(wan) {
                None => missing.push(format!("{shown_name} {shape:?}")),
                Some((file_name, got)) => {
                    if got != shape {
                        misshaped.push(format!("{file_name}: file {got:?}, expected {shape:?}"));
                    }
                    names.insert(wan.clone(), file_name.clone());
                }
            }
        }
        let expected_set: std::collections::HashSet<&str> =
            expected.iter().map(|(n, _)| n.as_str()).collect();
        for (wan, (file_name, shape)) in &wan_shapes {
            if !expected_set.contains(wan.as_str()) {
                unexpected.push(format!("{file_name} {shape:?}"));
            }
        }
        if !(missing.is_empty() && unexpected.is_empty() && misshaped.is_empty()) {
            return Err(TextError::KeyMismatch {
                files: shown,
                layout: format!("{layout:?}"),
                missing,
                unexpected,
                misshaped,
            });
        }
        Ok(Self {
            files: files.to_vec(),
            format,
            layout,
            names,
            ignored,
            cfg,
        })
    }

    /// Tensors of the files that were skipped on purpose: the `decoder.*` and `lm_head.weight`
    /// of a full transformers T5 checkpoint (empty for an encoder-only one).
    pub fn ignored(&self) -> &[String] {
        &self.ignored
    }

    /// The (inferred or declared) config the weights were checked against.
    pub fn config(&self) -> &Umt5Config {
        &self.cfg
    }

    /// Which key layout the files use.
    pub fn layout(&self) -> KeyLayout {
        self.layout
    }

    /// The weight files.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// A VarBuilder over the files that answers Wan names and converts to `dtype` on load.
    pub fn var_builder(
        &self,
        dtype: DType,
        device: &Device,
    ) -> Result<VarBuilder<'static>, TextError> {
        let wrap = |e: candle_core::Error| TextError::Weights {
            path: self.files[0].clone(),
            msg: e.to_string(),
        };
        let vb = match self.format {
            WeightFormat::Safetensors => {
                let st =
                    StreamedSafetensors::open(&self.files).map_err(|msg| TextError::Weights {
                        path: self.files[0].clone(),
                        msg,
                    })?;
                VarBuilder::from_backend(Box::new(st), dtype, device.clone())
            }
            WeightFormat::Pth => {
                if self.files.len() != 1 {
                    return Err(TextError::Weights {
                        path: self.files[0].clone(),
                        msg: "several .pth files: pass exactly one".into(),
                    });
                }
                VarBuilder::from_pth(&self.files[0], dtype, device).map_err(wrap)?
            }
        };
        let names = self.names.clone();
        Ok(
            vb.rename_f(move |wan: &str| {
                names.get(wan).cloned().unwrap_or_else(|| wan.to_string())
            }),
        )
    }

    /// Build the encoder in `dtype` (f32, or bf16 as FastWAM runs it) on `device`.
    pub fn load(&self, dtype: DType, device: &Device) -> Result<Umt5Encoder, TextError> {
        let vb = self.var_builder(dtype, device)?;
        Umt5Encoder::new(&self.cfg, vb).map_err(|e| TextError::Weights {
            path: self.files[0].clone(),
            msg: e.to_string(),
        })
    }
}

fn weight_format(path: &Path) -> Result<WeightFormat, TextError> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("safetensors") => Ok(WeightFormat::Safetensors),
        Some("pth") | Some("pt") | Some("bin") => Ok(WeightFormat::Pth),
        _ => Err(TextError::Weights {
            path: path.to_path_buf(),
            msg: "unknown weights format: expected .safetensors or .pth/.pt/.bin".into(),
        }),
    }
}

/// Name → shape of every tensor in `files`.
fn list_tensors(
    files: &[PathBuf],
    format: WeightFormat,
) -> Result<BTreeMap<String, Vec<usize>>, TextError> {
    let mut out = BTreeMap::new();
    for f in files {
        let err = |msg: String| TextError::Weights {
            path: f.clone(),
            msg,
        };
        if weight_format(f)? != format {
            return Err(err("mixed weight formats in one encoder".into()));
        }
        match format {
            WeightFormat::Safetensors => {
                let st = StreamedSafetensors::open(std::slice::from_ref(f)).map_err(err)?;
                for (name, shape) in st.shapes() {
                    out.insert(name.clone(), shape.clone());
                }
            }
            WeightFormat::Pth => {
                let infos = candle_core::pickle::read_pth_tensor_info(f, false, None)
                    .map_err(|e| err(format!("not a torch state dict: {e}")))?;
                for ti in infos {
                    out.insert(ti.name, ti.layout.dims().to_vec());
                }
            }
        }
    }
    Ok(out)
}

/// Config from the shapes of the Wan-named tensors.
fn infer_config(shapes: &BTreeMap<String, (String, Vec<usize>)>) -> Result<Umt5Config, String> {
    let get = |name: &str, rank: usize| -> Result<Vec<usize>, String> {
        let (file_name, s) = shapes
            .get(name)
            .ok_or_else(|| format!("cannot infer the config: tensor {name} is missing"))?;
        if s.len() != rank {
            return Err(format!("{file_name} has shape {s:?}, expected rank {rank}"));
        }
        Ok(s.clone())
    };
    let emb = get("token_embedding.weight", 2)?;
    let mut num_layers = 0;
    while shapes.contains_key(&format!("blocks.{num_layers}.norm1.weight")) {
        num_layers += 1;
    }
    if num_layers == 0 {
        return Err("cannot infer the config: no blocks.0.norm1.weight".into());
    }
    let q = get("blocks.0.attn.q.weight", 2)?;
    let fc1 = get("blocks.0.ffn.fc1.weight", 2)?;
    let shared_pos = shapes.contains_key("pos_embedding.embedding.weight");
    let pos = if shared_pos {
        get("pos_embedding.embedding.weight", 2)?
    } else {
        get("blocks.0.pos_embedding.embedding.weight", 2)?
    };
    let cfg = Umt5Config {
        vocab: emb[0],
        dim: emb[1],
        dim_attn: q[0],
        dim_ffn: fc1[0],
        num_heads: pos[1],
        num_layers,
        num_buckets: pos[0],
        shared_pos,
        max_dist: 128,
        eps: 1e-6,
    };
    cfg.validate()?;
    Ok(cfg)
}

/// The shards `dir/model.safetensors.index.json` lists (its `weight_map` values, sorted,
/// deduplicated), each checked to exist; `None` without an index.
fn indexed_shards(dir: &Path) -> Result<Option<Vec<PathBuf>>, TextError> {
    let index = dir.join("model.safetensors.index.json");
    if !index.is_file() {
        return Ok(None);
    }
    let bad = |msg: String| TextError::Weights {
        path: index.clone(),
        msg,
    };
    let shards = crate::util::index_shard_names(&index).map_err(bad)?;
    let missing: Vec<&str> = shards
        .iter()
        .map(String::as_str)
        .filter(|s| !dir.join(s).is_file())
        .collect();
    if !missing.is_empty() {
        return Err(bad(format!(
            "shard(s) {} listed in weight_map are not in {} (download every shard, e.g. \
             `huggingface-cli download REPO --include 'text_encoder/*'`)",
            missing.join(", "),
            dir.display()
        )));
    }
    Ok(Some(shards.iter().map(|s| dir.join(s)).collect()))
}

/// The weights inside a folder: Wan's file names first, then `model.safetensors`, the shards of
/// `model.safetensors.index.json`, `model-*.safetensors` shards, or the only
/// `.safetensors`/`.pth` there.
fn find_weight_files(dir: &Path) -> Result<Vec<PathBuf>, TextError> {
    for name in WAN_FILE_NAMES.iter().chain(["model.safetensors"].iter()) {
        let p = dir.join(name);
        if p.is_file() {
            return Ok(vec![p]);
        }
    }
    if let Some(shards) = indexed_shards(dir)? {
        return Ok(shards);
    }
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| TextError::Weights {
            path: dir.to_path_buf(),
            msg: e.to_string(),
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("safetensors") | Some("pth")
            )
        })
        .collect();
    candidates.sort();
    let shards: Vec<PathBuf> = candidates
        .iter()
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("model-") && n.ends_with(".safetensors"))
        })
        .cloned()
        .collect();
    if !shards.is_empty() {
        return Ok(shards);
    }
    match candidates.len() {
        1 => Ok(candidates),
        0 => Err(TextError::NotFound {
            what: "text-encoder weights".into(),
            path: dir.to_path_buf(),
            hint: format!(
                "expected {} (umT5), or model.safetensors / model.safetensors.index.json and \
                 its shards (transformers, e.g. LTX-Video's text_encoder/) in it",
                WAN_FILE_NAMES.join(" / ")
            ),
        }),
        _ => Err(TextError::Weights {
            path: dir.to_path_buf(),
            msg: format!(
                "several weight files ({}); pass the encoder's file itself",
                candidates
                    .iter()
                    .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }),
    }
}

/// `dir/config.json` when it is a umT5 or T5 config (transformers' `model_type` "umt5" / "t5",
/// or Wan's argument names); `None` when absent or when it describes another model (e.g. a Wan
/// DiT).
fn read_declared_config(dir: &Path) -> Result<Option<Umt5Config>, TextError> {
    let p = dir.join("config.json");
    let Ok(text) = std::fs::read_to_string(&p) else {
        return Ok(None);
    };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else {
        return Ok(None);
    };
    let is_t5_family = v
        .get("model_type")
        .and_then(|m| m.as_str())
        .and_then(super::EncoderFamily::from_model_type)
        .is_some()
        || v.get("wan_text_encoder").is_some()
        || v.get("hf_umt5").is_some();
    if !is_t5_family {
        return Ok(None);
    }
    Umt5Config::from_json_str(&text, &p.display().to_string()).map(Some)
}
