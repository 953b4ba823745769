//! DINOv3 ViT (Siméoni et al. 2025, "DINOv3", arXiv:2508.10104) as Hugging Face transformers'
//! `DINOv3ViTModel` computes it in eval mode, loading the checkpoints `save_pretrained` writes
//! (e.g. `facebook/dinov3-vitb16-pretrain-lvd1689m`). Inference only: the teacher is frozen,
//! so the forward uses candle's fused, non-differentiable ops and, on CPU in f32, the fused
//! kernels of [`super::cpu`].
//!
//! On-disk keys, which the struct fields below mirror:
//! ```text
//! embeddings.cls_token                [1, 1, D]
//! embeddings.register_tokens          [1, R, D]     (R may be 0)
//! embeddings.mask_token               [1, 1, D]     (unused at inference, ignored)
//! embeddings.patch_embeddings.weight  [D, C, p, p]  (+ .bias [D])
//! layer.N.norm1.{weight,bias}         [D]
//! layer.N.attention.{q,k,v,o}_proj.weight [D, D]   (+ .bias [D] per query/key/value/proj_bias)
//! layer.N.layer_scale1.lambda1        [D]
//! layer.N.norm2.{weight,bias}         [D]
//! layer.N.mlp.{up,down}_proj.*        plain MLP, or {gate,up,down}_proj.* when use_gated_mlp
//! layer.N.layer_scale2.lambda1        [D]
//! norm.{weight,bias}                  [D]
//! ```
//! `model.layer.N.*` (the in-memory `state_dict` names) is accepted for `layer.N.*`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, IndexOp, Tensor};
use serde::{Deserialize, Serialize};

use super::cpu;
use super::error::{ShapeMismatch, TeacherError};

type Result<T> = std::result::Result<T, TeacherError>;

fn d_patch() -> usize {
    16
}
fn d_hidden() -> usize {
    384
}
fn d_inter() -> usize {
    1536
}
fn d_layers() -> usize {
    12
}
fn d_heads() -> usize {
    6
}
fn d_act() -> String {
    "gelu".into()
}
fn d_eps() -> f64 {
    1e-5
}
fn d_theta() -> f64 {
    100.0
}
fn d_image() -> usize {
    224
}
fn d_channels() -> usize {
    3
}
fn d_true() -> bool {
    true
}
fn d_one() -> f64 {
    1.0
}
fn d_rescale() -> Option<f64> {
    Some(2.0)
}
fn d_init() -> f64 {
    0.02
}

/// `config.json` of a DINOv3 ViT, with Hugging Face's field names and `DINOv3ViTConfig`'s
/// defaults. Fields HF writes that do not affect inference (`architectures`, `stage_names`,
/// `out_features`, `transformers_version`, ...) are ignored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dinov3Config {
    /// Patch side p (the patch conv is p×p with stride p).
    #[serde(default = "d_patch")]
    pub patch_size: usize,
    /// Model width D.
    #[serde(default = "d_hidden")]
    pub hidden_size: usize,
    /// MLP hidden width.
    #[serde(default = "d_inter")]
    pub intermediate_size: usize,
    /// Number of transformer layers.
    #[serde(default = "d_layers")]
    pub num_hidden_layers: usize,
    /// Attention heads (head_dim = D / heads, must be a multiple of 4 for the 2D RoPE).
    #[serde(default = "d_heads")]
    pub num_attention_heads: usize,
    /// MLP activation: `gelu` (exact erf), `gelu_pytorch_tanh`/`gelu_new` (tanh approx.),
    /// `silu`/`swish` or `relu`.
    #[serde(default = "d_act")]
    pub hidden_act: String,
    /// Training only.
    #[serde(default)]
    pub attention_dropout: f64,
    /// Training only.
    #[serde(default = "d_init")]
    pub initializer_range: f64,
    /// LayerNorm epsilon.
    #[serde(default = "d_eps")]
    pub layer_norm_eps: f64,
    /// RoPE base θ.
    #[serde(default = "d_theta")]
    pub rope_theta: f64,
    /// Nominal training resolution (any multiple of `patch_size` works at inference).
    #[serde(default = "d_image")]
    pub image_size: usize,
    /// Input channels C.
    #[serde(default = "d_channels")]
    pub num_channels: usize,
    /// `q_proj` has a bias.
    #[serde(default = "d_true")]
    pub query_bias: bool,
    /// `k_proj` has a bias (false in every released checkpoint).
    #[serde(default)]
    pub key_bias: bool,
    /// `v_proj` has a bias.
    #[serde(default = "d_true")]
    pub value_bias: bool,
    /// `o_proj` has a bias.
    #[serde(default = "d_true")]
    pub proj_bias: bool,
    /// MLP projections have biases.
    #[serde(default = "d_true")]
    pub mlp_bias: bool,
    /// Initial LayerScale value (training only; the loaded `lambda1` is used).
    #[serde(default = "d_one")]
    pub layerscale_value: f64,
    /// Training only.
    #[serde(default)]
    pub drop_path_rate: f64,
    /// `down(act(gate(x)) * up(x))` instead of `down(act(up(x)))`.
    #[serde(default)]
    pub use_gated_mlp: bool,
    /// Register tokens R between CLS and the patches.
    #[serde(default)]
    pub num_register_tokens: usize,
    /// Training-only RoPE augmentation.
    #[serde(default)]
    pub pos_embed_shift: Option<f64>,
    /// Training-only RoPE augmentation.
    #[serde(default)]
    pub pos_embed_jitter: Option<f64>,
    /// Training-only RoPE augmentation.
    #[serde(default = "d_rescale")]
    pub pos_embed_rescale: Option<f64>,
    /// HF `model_type`; must be `dinov3_vit` when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_type: Option<String>,
}

impl Default for Dinov3Config {
    fn default() -> Self {
        serde_json::from_str("{}").expect("all fields have defaults")
    }
}

/// MLP activation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// Exact erf GELU (`"gelu"`).
    GeluErf,
    /// tanh-approximated GELU (`"gelu_pytorch_tanh"`, `"gelu_new"`).
    GeluTanh,
    /// `x * sigmoid(x)` (`"silu"`, `"swish"`).
    Silu,
    /// `max(x, 0)`.
    Relu,
}

impl Act {
    fn from_hf(name: &str) -> Option<Self> {
        Some(match name {
            "gelu" => Act::GeluErf,
            "gelu_pytorch_tanh" | "gelu_new" => Act::GeluTanh,
            "silu" | "swish" => Act::Silu,
            "relu" => Act::Relu,
            _ => return None,
        })
    }

    fn apply(self, xs: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Act::GeluErf => xs.gelu_erf(),
            Act::GeluTanh => xs.gelu(),
            Act::Silu => xs.silu(),
            Act::Relu => xs.relu(),
        }
    }
}

impl Dinov3Config {
    /// Read and validate `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        super::read_json_config(path, "config.json", Self::validate)
    }

    /// ViT-B/16 as released (`facebook/dinov3-vitb16-pretrain-lvd1689m`).
    pub fn vitb16() -> Self {
        Self {
            hidden_size: 768,
            intermediate_size: 3072,
            num_attention_heads: 12,
            num_register_tokens: 4,
            model_type: Some("dinov3_vit".into()),
            ..Self::default()
        }
    }

    /// Per-head width D / heads.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads.max(1)
    }

    /// The parsed activation (valid after [`Self::validate`]).
    pub fn act(&self) -> Act {
        Act::from_hf(&self.hidden_act).unwrap_or(Act::GeluErf)
    }

    /// Check the cross-field facts the forward relies on. Returns what is wrong.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if let Some(mt) = &self.model_type {
            if mt != "dinov3_vit" {
                return Err(format!(
                    "model_type is {mt:?}, expected \"dinov3_vit\" (a DINOv3ViTModel checkpoint)"
                ));
            }
        }
        let pos = [
            ("patch_size", self.patch_size),
            ("hidden_size", self.hidden_size),
            ("intermediate_size", self.intermediate_size),
            ("num_hidden_layers", self.num_hidden_layers),
            ("num_attention_heads", self.num_attention_heads),
            ("num_channels", self.num_channels),
        ];
        for (k, v) in pos {
            if v == 0 {
                return Err(format!("{k} must be > 0"));
            }
        }
        if !self.hidden_size.is_multiple_of(self.num_attention_heads) {
            return Err(format!(
                "hidden_size {} is not divisible by num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            ));
        }
        if !self.head_dim().is_multiple_of(4) {
            return Err(format!(
                "head_dim {} (hidden_size / num_attention_heads) must be a multiple of 4 for the 2D RoPE",
                self.head_dim()
            ));
        }
        if Act::from_hf(&self.hidden_act).is_none() {
            return Err(format!(
                "hidden_act {:?} is not supported; use gelu, gelu_pytorch_tanh, gelu_new, silu, swish or relu",
                self.hidden_act
            ));
        }
        if self.layer_norm_eps.is_nan()
            || self.rope_theta.is_nan()
            || self.layer_norm_eps <= 0.0
            || self.rope_theta <= 0.0
        {
            return Err("layer_norm_eps and rope_theta must be > 0".into());
        }
        Ok(())
    }

    /// Tokens per image at `h`×`w`: 1 + R + (h/p)(w/p).
    pub fn num_tokens(&self, h: usize, w: usize) -> usize {
        1 + self.num_register_tokens + (h / self.patch_size) * (w / self.patch_size)
    }

    /// Every tensor the architecture needs, with its on-disk key and shape, in file order.
    pub fn expected_tensors(&self) -> Vec<(String, Vec<usize>)> {
        let d = self.hidden_size;
        let i = self.intermediate_size;
        let p = self.patch_size;
        let mut v: Vec<(String, Vec<usize>)> = vec![
            ("embeddings.cls_token".into(), vec![1, 1, d]),
            (
                "embeddings.register_tokens".into(),
                vec![1, self.num_register_tokens, d],
            ),
            (
                "embeddings.patch_embeddings.weight".into(),
                vec![d, self.num_channels, p, p],
            ),
            ("embeddings.patch_embeddings.bias".into(), vec![d]),
        ];
        for l in 0..self.num_hidden_layers {
            let pre = format!("layer.{l}");
            let mut add = |k: &str, s: Vec<usize>| v.push((format!("{pre}.{k}"), s));
            add("norm1.weight", vec![d]);
            add("norm1.bias", vec![d]);
            for (name, bias) in [
                ("q_proj", self.query_bias),
                ("k_proj", self.key_bias),
                ("v_proj", self.value_bias),
                ("o_proj", self.proj_bias),
            ] {
                add(&format!("attention.{name}.weight"), vec![d, d]);
                if bias {
                    add(&format!("attention.{name}.bias"), vec![d]);
                }
            }
            add("layer_scale1.lambda1", vec![d]);
            add("norm2.weight", vec![d]);
            add("norm2.bias", vec![d]);
            let mut lin = |name: &str, out: usize, inp: usize| {
                add(&format!("mlp.{name}.weight"), vec![out, inp]);
                if self.mlp_bias {
                    add(&format!("mlp.{name}.bias"), vec![out]);
                }
            };
            if self.use_gated_mlp {
                lin("gate_proj", i, d);
            }
            lin("up_proj", i, d);
            lin("down_proj", d, i);
            add("layer_scale2.lambda1", vec![d]);
        }
        v.push(("norm.weight".into(), vec![d]));
        v.push(("norm.bias".into(), vec![d]));
        v
    }
}

/// Tensors stored in the file but deliberately not used (documented in docs/teacher.md).
const IGNORED_KEYS: &[&str] = &["embeddings.mask_token"];

/// Map an on-disk key to its canonical (`save_pretrained`) name.
fn canonical_key(k: &str) -> &str {
    match k.strip_prefix("model.") {
        Some(rest) if rest.starts_with("layer.") => rest,
        _ => k,
    }
}

/// Strictly load the weights of `cfg` from a safetensors file: every expected tensor must be
/// present with the right shape and nothing else may be there (except [`IGNORED_KEYS`]).
/// All problems are reported together. Tensors are cast to `dtype` on `device`.
pub fn load_weights(
    path: &Path,
    cfg: &Dinov3Config,
    device: &Device,
    dtype: DType,
) -> Result<BTreeMap<String, Tensor>> {
    let werr = |source| TeacherError::Weights {
        path: path.into(),
        source,
    };
    // SAFETY: the file is memory-mapped read-only; it must not be modified while loading,
    // which is the usual contract of safetensors loaders.
    let st = unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }.map_err(werr)?;
    let mut on_disk: BTreeMap<String, (String, Vec<usize>)> = BTreeMap::new();
    let mut unexpected = Vec::new();
    for (name, view) in st.tensors() {
        let canon = canonical_key(&name).to_string();
        if on_disk.contains_key(&canon) {
            // both `layer.N.x` and `model.layer.N.x`
            unexpected.push(name);
            continue;
        }
        on_disk.insert(canon, (name, view.shape().to_vec()));
    }
    let expected = cfg.expected_tensors();
    let mut missing = Vec::new();
    let mut mismatched = Vec::new();
    for (k, shape) in &expected {
        match on_disk.get(k) {
            None => missing.push(k.clone()),
            Some((name, found)) if found != shape => mismatched.push(ShapeMismatch {
                name: name.clone(),
                expected: shape.clone(),
                found: found.clone(),
            }),
            Some(_) => {}
        }
    }
    let expected_keys: std::collections::HashSet<&str> =
        expected.iter().map(|(k, _)| k.as_str()).collect();
    for (canon, (name, _)) in &on_disk {
        if !expected_keys.contains(canon.as_str()) && !IGNORED_KEYS.contains(&canon.as_str()) {
            unexpected.push(name.clone());
        }
    }
    unexpected.sort();
    if !(missing.is_empty() && unexpected.is_empty() && mismatched.is_empty()) {
        return Err(TeacherError::WeightMismatch {
            path: path.into(),
            missing,
            unexpected,
            mismatched,
        });
    }
    let mut out = BTreeMap::new();
    for (k, _) in &expected {
        let (name, _) = &on_disk[k];
        let t = st.load(name, device).map_err(werr)?;
        let t = if t.dtype() == dtype {
            t
        } else {
            t.to_dtype(dtype).map_err(werr)?
        };
        out.insert(k.clone(), t);
    }
    Ok(out)
}

/// LayerNorm over the last dim.
#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl Norm {
    fn new(w: &mut Weights, prefix: &str, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: w.take(&format!("{prefix}.weight"))?,
            bias: w.take(&format!("{prefix}.bias"))?,
            eps: eps as f32,
        })
    }

    /// # Shapes
    /// `xs`: [.., D] -> [.., D]
    fn forward(&self, xs: &Tensor, fast: bool) -> candle_core::Result<Tensor> {
        if fast {
            cpu::layer_norm(xs, &self.weight, &self.bias, self.eps)
        } else {
            candle_nn::ops::layer_norm(&xs.contiguous()?, &self.weight, &self.bias, self.eps)
        }
    }
}

/// A linear layer `x W^T + b` whose bias is applied by the caller's fused kernel on the fast
/// path.
#[derive(Debug, Clone)]
struct Linear {
    /// [out, in]
    weight: Tensor,
    /// [out]
    bias: Option<Tensor>,
}

impl Linear {
    fn new(w: &mut Weights, prefix: &str, bias: bool) -> Result<Self> {
        Ok(Self {
            weight: w.take(&format!("{prefix}.weight"))?,
            bias: if bias {
                Some(w.take(&format!("{prefix}.bias"))?)
            } else {
                None
            },
        })
    }

    /// Stack several linears that read the same input into one ([out1+out2+.., in]); absent
    /// biases become zeros when any is present (adding 0.0 is exact).
    fn fuse(parts: &[Linear]) -> Result<Self> {
        let ws: Vec<&Tensor> = parts.iter().map(|p| &p.weight).collect();
        let weight = Tensor::cat(&ws, 0)?;
        let bias = if parts.iter().any(|p| p.bias.is_some()) {
            let bs = parts
                .iter()
                .map(|p| match &p.bias {
                    Some(b) => Ok(b.clone()),
                    None => Tensor::zeros(p.weight.dim(0)?, p.weight.dtype(), p.weight.device()),
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            Some(Tensor::cat(&bs, 0)?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// `x W^T` without the bias.
    ///
    /// # Shapes
    /// `xs`: [n, in] -> [n, out]
    fn matmul(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        xs.matmul(&self.weight.t()?)
    }

    /// `x W^T + b`.
    ///
    /// # Shapes
    /// `xs`: [n, in] -> [n, out]
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let ys = self.matmul(xs)?;
        match &self.bias {
            Some(b) => ys.broadcast_add(b),
            None => Ok(ys),
        }
    }
}

/// Weight map that hands out each tensor once.
struct Weights {
    map: BTreeMap<String, Tensor>,
    path: PathBuf,
}

impl Weights {
    fn take(&mut self, k: &str) -> Result<Tensor> {
        self.map
            .remove(k)
            .ok_or_else(|| TeacherError::WeightMismatch {
                path: self.path.clone(),
                missing: vec![k.into()],
                unexpected: vec![],
                mismatched: vec![],
            })
    }
}

#[derive(Debug, Clone)]
enum Mlp {
    /// `down(act(up(x)))`
    Plain { up: Linear, down: Linear },
    /// `down(act(gate(x)) * up(x))`, `gate_up` = [gate; up] stacked.
    Gated { gate_up: Linear, down: Linear },
}

#[derive(Debug, Clone)]
struct Layer {
    norm1: Norm,
    /// [q; k; v] stacked: weight [3D, D].
    qkv: Linear,
    o: Linear,
    ls1: Tensor,
    norm2: Norm,
    mlp: Mlp,
    ls2: Tensor,
}

impl Layer {
    fn new(w: &mut Weights, cfg: &Dinov3Config, l: usize) -> Result<Self> {
        let pre = format!("layer.{l}");
        let att = |n: &str| format!("{pre}.attention.{n}");
        let q = Linear::new(w, &att("q_proj"), cfg.query_bias)?;
        let k = Linear::new(w, &att("k_proj"), cfg.key_bias)?;
        let v = Linear::new(w, &att("v_proj"), cfg.value_bias)?;
        let qkv = Linear::fuse(&[q, k, v])?;
        let o = Linear::new(w, &att("o_proj"), cfg.proj_bias)?;
        let mlp_l =
            |w: &mut Weights, n: &str| Linear::new(w, &format!("{pre}.mlp.{n}"), cfg.mlp_bias);
        let mlp = if cfg.use_gated_mlp {
            let gate = mlp_l(w, "gate_proj")?;
            let up = mlp_l(w, "up_proj")?;
            Mlp::Gated {
                gate_up: Linear::fuse(&[gate, up])?,
                down: mlp_l(w, "down_proj")?,
            }
        } else {
            Mlp::Plain {
                up: mlp_l(w, "up_proj")?,
                down: mlp_l(w, "down_proj")?,
            }
        };
        Ok(Self {
            norm1: Norm::new(w, &format!("{pre}.norm1"), cfg.layer_norm_eps)?,
            qkv,
            o,
            ls1: w.take(&format!("{pre}.layer_scale1.lambda1"))?,
            norm2: Norm::new(w, &format!("{pre}.norm2"), cfg.layer_norm_eps)?,
            mlp,
            ls2: w.take(&format!("{pre}.layer_scale2.lambda1"))?,
        })
    }
}

/// RoPE tables for one patch grid.
#[derive(Debug, Clone)]
pub struct Rope {
    /// cos of the angles, HF layout (tiled twice): [N, head_dim] f32, N = nh·nw.
    pub cos: Tensor,
    /// sin of the angles: [N, head_dim] f32.
    pub sin: Tensor,
}

/// The 2D RoPE of `DINOv3ViTRopePositionEmbedding` for an `nh`×`nw` patch grid, computed in
/// f32 in HF's order: `inv_freq = 1/θ^(arange(0,1,4/hd))`, patch centres
/// `c = 2(i+0.5)/n − 1`, `angles = 2π·[c_y·inv_freq, c_x·inv_freq]` tiled to head_dim.
///
/// # Shapes
/// returns cos, sin: [nh·nw, head_dim] (row-major patches)
pub fn rope_tables(cfg: &Dinov3Config, nh: usize, nw: usize) -> (Vec<f32>, Vec<f32>) {
    let hd = cfg.head_dim();
    let nf = hd / 4;
    let theta = cfg.rope_theta as f32;
    let step = 4.0f32 / hd as f32;
    let inv_freq: Vec<f32> = (0..nf)
        .map(|i| 1.0f32 / theta.powf(i as f32 * step))
        .collect();
    let coord = |i: usize, n: usize| ((i as f32 + 0.5) / n as f32) * 2.0 - 1.0;
    let two_pi = 2.0 * std::f32::consts::PI;
    let mut cos = Vec::with_capacity(nh * nw * hd);
    let mut sin = Vec::with_capacity(nh * nw * hd);
    let mut ang = vec![0f32; hd / 2];
    for y in 0..nh {
        for x in 0..nw {
            let (cy, cx) = (two_pi * coord(y, nh), two_pi * coord(x, nw));
            for (j, f) in inv_freq.iter().enumerate() {
                ang[j] = cy * f;
                ang[nf + j] = cx * f;
            }
            for _ in 0..2 {
                cos.extend(ang.iter().map(|a| a.cos()));
                sin.extend(ang.iter().map(|a| a.sin()));
            }
        }
    }
    (cos, sin)
}

/// The DINOv3 ViT backbone (`DINOv3ViTModel`).
#[derive(Debug, Clone)]
pub struct Dinov3Vit {
    cfg: Dinov3Config,
    /// [1, 1, D]
    cls_token: Tensor,
    /// [1, R, D]; None when R = 0.
    register_tokens: Option<Tensor>,
    /// Patch conv as a matmul: weight [D, C·p·p], bias [D].
    patch: Linear,
    layers: Vec<Layer>,
    norm: Norm,
    device: Device,
    dtype: DType,
    kernels: Kernels,
}

/// Which forward implementation to use (chosen per model here, and process-wide through
/// [`crate::nn::kernels`]).
pub use crate::nn::kernels::Kernels;

impl Dinov3Vit {
    /// Build from strictly loaded weights ([`load_weights`]).
    pub fn new(
        cfg: Dinov3Config,
        weights: BTreeMap<String, Tensor>,
        path: &Path,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let mut w = Weights {
            map: weights,
            path: path.into(),
        };
        let d = cfg.hidden_size;
        let cls_token = w.take("embeddings.cls_token")?;
        let reg = w.take("embeddings.register_tokens")?;
        let register_tokens = (cfg.num_register_tokens > 0).then_some(reg);
        let pw = w.take("embeddings.patch_embeddings.weight")?;
        let patch = Linear {
            weight: pw.reshape((d, ()))?,
            bias: Some(w.take("embeddings.patch_embeddings.bias")?),
        };
        let layers = (0..cfg.num_hidden_layers)
            .map(|l| Layer::new(&mut w, &cfg, l))
            .collect::<Result<Vec<_>>>()?;
        let norm = Norm::new(&mut w, "norm", cfg.layer_norm_eps)?;
        Ok(Self {
            cfg,
            cls_token,
            register_tokens,
            patch,
            layers,
            norm,
            device: device.clone(),
            dtype,
            kernels: Kernels::Auto,
        })
    }

    /// Strictly load `config`'s model from a safetensors file.
    pub fn load(
        cfg: Dinov3Config,
        weights_path: &Path,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        check_dtype(device, dtype)?;
        let w = load_weights(weights_path, &cfg, device, dtype)?;
        Self::new(cfg, w, weights_path, device, dtype)
    }

    /// Choose the kernels: [`Kernels::Generic`] always runs candle ops; [`Kernels::Auto`] runs
    /// the fused CPU kernels when [`crate::nn::kernels::use_fast_cpu`] allows it (CPU, f32, the
    /// generic path not forced).
    pub fn set_kernels(&mut self, k: Kernels) {
        self.kernels = k;
    }

    /// Whether this forward runs the fused CPU kernels.
    fn fast(&self) -> bool {
        self.kernels == Kernels::Auto && crate::nn::kernels::use_fast_cpu(&self.device, self.dtype)
    }

    /// The config.
    pub fn config(&self) -> &Dinov3Config {
        &self.cfg
    }

    /// Device of the weights.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Dtype of the weights and activations.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// HF `model.rotary_emb(pixel_values)` for an `h`×`w` input, as f32 tensors on the model's
    /// device.
    ///
    /// # Shapes
    /// returns cos, sin: [(h/p)(w/p), head_dim]
    pub fn rope(&self, h: usize, w: usize) -> Result<Rope> {
        let p = self.cfg.patch_size;
        let (nh, nw) = (h / p, w / p);
        let (cos, sin) = rope_tables(&self.cfg, nh, nw);
        let hd = self.cfg.head_dim();
        Ok(Rope {
            cos: Tensor::from_vec(cos, (nh * nw, hd), &self.device)?,
            sin: Tensor::from_vec(sin, (nh * nw, hd), &self.device)?,
        })
    }

    fn check_input(&self, pixel_values: &Tensor) -> Result<(usize, usize, usize)> {
        let dims = pixel_values.dims();
        let p = self.cfg.patch_size;
        let c = self.cfg.num_channels;
        match *dims {
            [b, ch, h, w] if ch == c && b > 0 && h % p == 0 && w % p == 0 && h > 0 && w > 0 => {
                Ok((b, h, w))
            }
            _ => Err(TeacherError::Input(format!(
                "pixel_values must be [B>0, {c}, H, W] with H and W positive multiples of the patch size {p}, got {dims:?}"
            ))),
        }
    }

    /// Patch conv + CLS + registers.
    ///
    /// # Shapes
    /// `pv`: [B, C, H, W] (model dtype and device) -> [B, T, D]
    fn embed(&self, pv: &Tensor) -> candle_core::Result<Tensor> {
        let (b, c, h, w) = pv.dims4()?;
        let p = self.cfg.patch_size;
        let (nh, nw) = (h / p, w / p);
        let d = self.cfg.hidden_size;
        // stride-p conv with a p×p kernel = matmul over non-overlapping patches
        let patches = pv
            .reshape((b, c, nh, p, nw, p))?
            .permute((0, 2, 4, 1, 3, 5))? // [b, nh, nw, c, p, p]
            .contiguous()?
            .reshape((b * nh * nw, c * p * p))?;
        let xs = self.patch.forward(&patches)?.reshape((b, nh * nw, d))?; // [b, N, d]
        let mut parts = vec![self.cls_token.broadcast_as((b, 1, d))?];
        if let Some(r) = &self.register_tokens {
            parts.push(r.broadcast_as((b, self.cfg.num_register_tokens, d))?);
        }
        parts.push(xs);
        Tensor::cat(&parts, 1) // [b, t, d]
    }

    /// One layer, candle ops (any device/dtype).
    ///
    /// # Shapes
    /// `xs`: [B, T, D]; `cos`/`sin`: [T, head_dim/2] (identity rows for CLS/registers) -> [B, T, D]
    fn layer_generic(
        &self,
        layer: &Layer,
        xs: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
    ) -> candle_core::Result<Tensor> {
        let (b, t, d) = xs.dims3()?;
        let nh = self.cfg.num_attention_heads;
        let hd = d / nh;
        let h = layer.norm1.forward(xs, false)?.reshape((b * t, d))?;
        let qkv = layer
            .qkv
            .forward(&h)?
            .reshape((b, t, 3, nh, hd))?
            .permute((2, 0, 3, 1, 4))? // [3, b, nh, t, hd]
            .contiguous()?;
        let q = candle_nn::rotary_emb::rope(&qkv.i(0)?, cos, sin)?;
        let k = candle_nn::rotary_emb::rope(&qkv.i(1)?, cos, sin)?;
        let v = qkv.i(2)?;
        let scale = (hd as f64).powf(-0.5);
        let att = (q * scale)?.matmul(&k.t()?)?; // [b, nh, t, t]
        let att =
            candle_nn::ops::softmax_last_dim(&att.to_dtype(DType::F32)?)?.to_dtype(v.dtype())?;
        let o = att
            .matmul(&v)? // [b, nh, t, hd]
            .transpose(1, 2)?
            .reshape((b * t, d))?;
        let o = layer.o.forward(&o)?.reshape((b, t, d))?;
        let xs = (xs + o.broadcast_mul(&layer.ls1)?)?;
        let h = layer.norm2.forward(&xs, false)?.reshape((b * t, d))?;
        let act = self.cfg.act();
        let m = match &layer.mlp {
            Mlp::Plain { up, down } => down.forward(&act.apply(&up.forward(&h)?)?)?,
            Mlp::Gated { gate_up, down } => {
                let gu = gate_up.forward(&h)?;
                let i = gu.dim(1)? / 2;
                let g = act.apply(&gu.narrow(1, 0, i)?)?;
                down.forward(&(g * gu.narrow(1, i, i)?)?)?
            }
        };
        xs + m.reshape((b, t, d))?.broadcast_mul(&layer.ls2)?
    }

    /// One layer, fused CPU f32 kernels.
    ///
    /// # Shapes
    /// `xs`: [B, T, D]; `rope`: [N, head_dim] cos and sin for the N patch tokens -> [B, T, D]
    fn layer_fast(
        &self,
        layer: &Layer,
        xs: &Tensor,
        cos: &[f32],
        sin: &[f32],
    ) -> candle_core::Result<Tensor> {
        let (b, t, d) = xs.dims3()?;
        let nh = self.cfg.num_attention_heads;
        let h = layer.norm1.forward(xs, true)?.reshape((b * t, d))?;
        let qkv = layer.qkv.matmul(&h)?; // [b*t, 3d], bias not yet added
        let o = cpu::attention(&qkv, layer.qkv.bias.as_ref(), (b, t, nh), cos, sin)?; // [b*t, d]
        let o = layer.o.matmul(&o)?;
        let xs = cpu::residual(
            &xs.reshape((b * t, d))?,
            &o,
            layer.o.bias.as_ref(),
            &layer.ls1,
        )?;
        let h = layer.norm2.forward(&xs, true)?;
        let act = self.cfg.act();
        let (hidden, down) = match &layer.mlp {
            Mlp::Plain { up, down } => {
                (cpu::bias_act(&up.matmul(&h)?, up.bias.as_ref(), act)?, down)
            }
            Mlp::Gated { gate_up, down } => (
                cpu::gated_act(&gate_up.matmul(&h)?, gate_up.bias.as_ref(), act)?,
                down,
            ),
        };
        let m = down.matmul(&hidden)?;
        cpu::residual(&xs, &m, down.bias.as_ref(), &layer.ls2)?.reshape((b, t, d))
    }

    /// Forward returning every layer's output too (HF `output_hidden_states=True`).
    ///
    /// # Shapes
    /// `pixel_values`: [B, C, H, W] -> (last_hidden_state [B, T, D], pooler [B, D],
    /// hidden_states: L+1 × [B, T, D]: embeddings, then each layer before the final norm).
    /// Outputs are in the model dtype on the model device.
    pub fn forward_with_hidden_states(
        &self,
        pixel_values: &Tensor,
        keep_hidden: bool,
    ) -> Result<(Tensor, Tensor, Vec<Tensor>)> {
        let (b, h, w) = self.check_input(pixel_values)?;
        let pv = pixel_values.to_device(&self.device)?.to_dtype(self.dtype)?;
        let p = self.cfg.patch_size;
        let (nh, nw) = (h / p, w / p);
        let n = nh * nw;
        let prefix = 1 + self.cfg.num_register_tokens;
        let t = prefix + n;
        let d = self.cfg.hidden_size;
        let mut xs = self.embed(&pv)?; // [b, t, d]
        let mut hidden = Vec::new();
        if keep_hidden {
            hidden.push(xs.clone());
        }
        let (cos, sin) = rope_tables(&self.cfg, nh, nw); // [n, hd] each
        let fast = self.fast();
        if fast {
            for layer in &self.layers {
                xs = self.layer_fast(layer, &xs, &cos, &sin)?;
                if keep_hidden {
                    hidden.push(xs.clone());
                }
            }
        } else {
            // candle's rope wants [t, hd/2] tables; CLS/registers get cos=1, sin=0 (identity).
            let hd = self.cfg.head_dim();
            let half = hd / 2;
            let mut c = vec![1f32; t * half];
            let mut s = vec![0f32; t * half];
            for i in 0..n {
                c[(prefix + i) * half..(prefix + i + 1) * half]
                    .copy_from_slice(&cos[i * hd..i * hd + half]);
                s[(prefix + i) * half..(prefix + i + 1) * half]
                    .copy_from_slice(&sin[i * hd..i * hd + half]);
            }
            let c = Tensor::from_vec(c, (t, half), &self.device)?.to_dtype(self.dtype)?;
            let s = Tensor::from_vec(s, (t, half), &self.device)?.to_dtype(self.dtype)?;
            for layer in &self.layers {
                xs = self.layer_generic(layer, &xs, &c, &s)?;
                if keep_hidden {
                    hidden.push(xs.clone());
                }
            }
        }
        let last = self.norm.forward(&xs, fast)?; // [b, t, d]
        let pooler = last.i((.., 0, ..))?.contiguous()?; // [b, d]
        debug_assert_eq!(last.dims(), &[b, t, d]);
        Ok((last, pooler, hidden))
    }

    /// HF `DINOv3ViTModel(pixel_values)`.
    ///
    /// # Shapes
    /// `pixel_values`: [B, C, H, W] (any device/dtype; moved and cast inside) ->
    /// (last_hidden_state [B, T, D], pooler_output [B, D]) in the model dtype,
    /// T = 1 + R + (H/p)(W/p), tokens ordered [CLS, registers, patches row-major].
    pub fn forward(&self, pixel_values: &Tensor) -> Result<(Tensor, Tensor)> {
        let (last, pooler, _) = self.forward_with_hidden_states(pixel_values, false)?;
        Ok((last, pooler))
    }
}

/// Reject dtypes that cannot run on `device`, with a message that says what to use.
pub fn check_dtype(device: &Device, dtype: DType) -> Result<()> {
    match dtype {
        DType::F32 => Ok(()),
        DType::BF16 | DType::F16 => Ok(()),
        other => Err(TeacherError::UnsupportedDType {
            dtype: other,
            device: format!("{device:?}"),
            msg: "the teacher runs in f32, bf16 or f16; use f32 for reference-exact targets".into(),
        }),
    }
}
