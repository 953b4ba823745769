//! The LTX-Video VAE **encoder** as GE-Act uses it: diffusers 0.32.0
//! `AutoencoderKLLTXVideo` / `LTXVideoEncoder3d` (Genie-Envisioner keeps a local copy in
//! `models/ltx_models/autoencoder_kl_ltx.py` at `7e007c7`), the posterior
//! (`DiagonalGaussianDistribution`) and GE-Act's latent normalisation
//! (`utils/data_utils.py::_normalize_latents`). ARCHITECTURE §10. Frozen: inference only.
//!
//! Checkpoint: a diffusers VAE folder (`Lightricks/LTX-Video` `vae/`: `config.json` +
//! `diffusion_pytorch_model.safetensors`, or a sharded `*.safetensors.index.json`). Keys:
//! `encoder.conv_in.conv`, `encoder.down_blocks.{i}.resnets.{j}.{conv1,conv2}.conv`,
//! `encoder.down_blocks.{i}.downsamplers.0.conv`, `encoder.down_blocks.{i}.conv_out.{conv1,conv2}.conv`
//! plus `.norm3` and `.conv_shortcut.conv`, `encoder.mid_block.resnets.{j}.{conv1,conv2}.conv`,
//! `encoder.conv_out.conv` (each conv `.weight [O, I, k, k, k]` + `.bias [O]`), and the buffers
//! `latents_mean [C]`, `latents_std [C]`. Decoder keys (`decoder.*`) are ignored.
//!
//! The math, on `x [N, 3, T, H, W]` in [−1, 1]:
//! 1. patchify p×p into `3·p²` channels, channel `c·p² + q_w·p + q_h` (width offset first);
//! 2. `conv_in` (causal k3); per down block: ResNet blocks, the stride-2 (t, h, w) causal
//!    downsampler when `spatio_temporal_scaling[i]`, the `conv_out` ResNet block when the width
//!    changes; the mid block's ResNet blocks;
//! 3. RMS over channels (eps 1e-8, no weight), SiLU, `conv_out` (causal k3) → `C + 1` channels:
//!    the mean and **one** shared log-variance, clamped to [−30, 20].
//!
//! Causal conv: time padded in front with `k − 1` copies of frame 0, h/w zero padding `k/2`.
//! ResNet block: `RMS → SiLU → conv1 → RMS → SiLU → conv2` plus the input, or, when the widths
//! differ, `conv_shortcut(LayerNorm(x))` (LayerNorm over channels with weight and bias, eps
//! `resnet_norm_eps`). A 1-frame input meets every causal conv as three copies of the same
//! frame, so the time taps are summed into one 2-D kernel there (same math, a third of the work:
//! GE-Act encodes every memory frame as its own 1-frame clip).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::nn::conv::time_taps_conv;
use crate::wam::{Result, WamError};

/// The posterior log-variance is clamped to this range (`DiagonalGaussianDistribution`).
pub const LOGVAR_RANGE: (f64, f64) = (-30.0, 20.0);

/// eps of the channel RMS norms (`norm1`, `norm2`, `norm_out`; fixed in diffusers).
pub const RMS_EPS: f64 = 1e-8;

/// The weights file of a diffusers VAE folder.
pub const WEIGHTS_FILE: &str = crate::wam::diffusers::WEIGHTS;

/// The index of a sharded diffusers VAE folder.
pub const WEIGHTS_INDEX_FILE: &str = crate::wam::diffusers::INDEX;

/// The encoder part of a diffusers `AutoencoderKLLTXVideo` `config.json`. Keys the encoder
/// does not read (the decoder's, `_class_name`, …) are accepted and ignored; missing keys take
/// diffusers' defaults, which are the LTX-Video 0.9.0 values ([`LtxVaeConfig::ltx_0_9_0`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LtxVaeConfig {
    /// Pixel channels (3).
    pub in_channels: usize,
    /// Latent channels C (128).
    pub latent_channels: usize,
    /// Encoder block widths (128, 256, 512, 512).
    pub block_out_channels: Vec<usize>,
    /// ResNet blocks per down block, then the mid block's count (4, 3, 3, 3, 4).
    pub layers_per_block: Vec<usize>,
    /// Per down block: a stride-2 (t, h, w) downsampler after its ResNet blocks (T, T, T, F).
    pub spatio_temporal_scaling: Vec<bool>,
    /// Spatial patch size p (4).
    pub patch_size: usize,
    /// Temporal patch size (1; the only supported value).
    pub patch_size_t: usize,
    /// eps of the shortcut LayerNorm `norm3` (1e-6).
    pub resnet_norm_eps: f64,
    /// `scaling_factor` of the normalisation `(μ − mean)·s/std` (1.0).
    pub scaling_factor: f64,
    /// Causal encoder convs (true; the only supported value).
    pub encoder_causal: bool,
    /// Newer diffusers configs: the down block classes (only `LTXVideoDownBlock3D`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub down_block_types: Option<Vec<String>>,
    /// Newer diffusers configs: the downsampler kinds (only `conv`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub downsample_type: Option<Vec<String>>,
    /// The original LTX config's log-variance mode (only `uniform`: one shared channel).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latent_log_var: Option<String>,
}

impl Default for LtxVaeConfig {
    fn default() -> Self {
        Self::ltx_0_9_0()
    }
}

impl LtxVaeConfig {
    /// The LTX-Video 0.9.0 (and 0.9.1) VAE encoder (`Lightricks/LTX-Video` `vae/config.json`).
    pub fn ltx_0_9_0() -> Self {
        Self {
            in_channels: 3,
            latent_channels: 128,
            block_out_channels: vec![128, 256, 512, 512],
            layers_per_block: vec![4, 3, 3, 3, 4],
            spatio_temporal_scaling: vec![true, true, true, false],
            patch_size: 4,
            patch_size_t: 1,
            resnet_norm_eps: 1e-6,
            scaling_factor: 1.0,
            encoder_causal: true,
            down_block_types: None,
            downsample_type: None,
            latent_log_var: None,
        }
    }

    /// Read a diffusers `config.json` and [`validate`](Self::validate) it.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| WamError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let cfg: Self = serde_json::from_str(&text)
            .map_err(|e| WamError::Config(format!("{}: {e}", path.display())))?;
        cfg.validate()
            .map_err(|e| WamError::Config(format!("{}: {}", path.display(), strip(e))))?;
        Ok(cfg)
    }

    /// Check what the encoder needs; the error names the key and its value.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(WamError::Config(m));
        let n = self.block_out_channels.len();
        if self.in_channels == 0 {
            return bad("in_channels = 0: must be at least 1".into());
        }
        if self.latent_channels == 0 {
            return bad("latent_channels = 0: must be at least 1".into());
        }
        if n == 0 || self.block_out_channels.contains(&0) {
            return bad(format!(
                "block_out_channels = {:?}: needs at least one block, every width ≥ 1",
                self.block_out_channels
            ));
        }
        if self.layers_per_block.len() != n + 1 {
            return bad(format!(
                "layers_per_block = {:?}: needs {} entries (one per down block of \
                 block_out_channels = {:?}, then the mid block)",
                self.layers_per_block,
                n + 1,
                self.block_out_channels
            ));
        }
        if self.spatio_temporal_scaling.len() != n {
            return bad(format!(
                "spatio_temporal_scaling = {:?}: needs {n} entries (one per down block of \
                 block_out_channels = {:?})",
                self.spatio_temporal_scaling, self.block_out_channels
            ));
        }
        if self.patch_size == 0 {
            return bad("patch_size = 0: must be at least 1".into());
        }
        if self.patch_size_t != 1 {
            return bad(format!(
                "patch_size_t = {}: only 1 is supported (LTX-Video 0.9.x)",
                self.patch_size_t
            ));
        }
        if !self.encoder_causal {
            return bad(
                "encoder_causal = false: only the causal encoder is supported (LTX-Video 0.9.x)"
                    .into(),
            );
        }
        if !(self.resnet_norm_eps.is_finite() && self.resnet_norm_eps > 0.0) {
            return bad(format!(
                "resnet_norm_eps = {}: must be a positive number",
                self.resnet_norm_eps
            ));
        }
        if !(self.scaling_factor.is_finite() && self.scaling_factor != 0.0) {
            return bad(format!(
                "scaling_factor = {}: must be a finite non-zero number",
                self.scaling_factor
            ));
        }
        if let Some(t) = &self.down_block_types {
            if t.len() != n || t.iter().any(|s| s != "LTXVideoDownBlock3D") {
                return bad(format!(
                    "down_block_types = {t:?}: only {n} × \"LTXVideoDownBlock3D\" is supported"
                ));
            }
        }
        if let Some(t) = &self.downsample_type {
            if t.len() != n || t.iter().any(|s| s != "conv") {
                return bad(format!(
                    "downsample_type = {t:?}: only {n} × \"conv\" is supported"
                ));
            }
        }
        if let Some(v) = &self.latent_log_var {
            if v != "uniform" {
                return bad(format!(
                    "latent_log_var = {v:?}: only \"uniform\" (one shared log-variance channel) \
                     is supported"
                ));
            }
        }
        Ok(())
    }

    /// Number of stride-2 downsamplers.
    fn n_down(&self) -> u32 {
        self.spatio_temporal_scaling.iter().filter(|&&s| s).count() as u32
    }

    /// Temporal compression (8 at 0.9.0): `T' = 1 + (T − 1)/temporal_factor`.
    pub fn temporal_factor(&self) -> usize {
        self.patch_size_t << self.n_down()
    }

    /// Spatial compression (32 at 0.9.0): `h = H/spatial_factor`.
    pub fn spatial_factor(&self) -> usize {
        self.patch_size << self.n_down()
    }

    /// The latent grid of a `T×H×W` clip, or an error naming the constraint: `T = 1 + k·tf`,
    /// `H` and `W` multiples of the spatial factor.
    pub fn latent_grid(&self, t: usize, h: usize, w: usize) -> Result<(usize, usize, usize)> {
        let (tf, sf) = (self.temporal_factor(), self.spatial_factor());
        if t == 0
            || !(t - 1).is_multiple_of(tf)
            || h == 0
            || !h.is_multiple_of(sf)
            || w == 0
            || !w.is_multiple_of(sf)
        {
            return Err(WamError::Input(format!(
                "LTX VAE input has T×H×W = {t}×{h}×{w}; this config needs T = 1 + {tf}·k \
                 (1, {}, {}, …) and H, W positive multiples of {sf}",
                1 + tf,
                1 + 2 * tf
            )));
        }
        Ok((1 + (t - 1) / tf, h / sf, w / sf))
    }

    /// Input width of down block `i` and its output width (`block_out[i + 1]`, or its own for
    /// the last block).
    fn block_widths(&self, i: usize) -> (usize, usize) {
        let b = &self.block_out_channels;
        (b[i], *b.get(i + 1).unwrap_or(&b[i]))
    }

    /// Every encoder key plus the two latent buffers, with its shape (diffusers names).
    pub fn param_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let mut m = BTreeMap::new();
        let conv = |m: &mut BTreeMap<String, Vec<usize>>, k: &str, o: usize, i: usize, ks| {
            m.insert(format!("{k}.conv.weight"), vec![o, i, ks, ks, ks]);
            m.insert(format!("{k}.conv.bias"), vec![o]);
        };
        let res = |m: &mut BTreeMap<String, Vec<usize>>, k: &str, i: usize, o: usize| {
            conv(m, &format!("{k}.conv1"), o, i, 3);
            conv(m, &format!("{k}.conv2"), o, o, 3);
            if i != o {
                m.insert(format!("{k}.norm3.weight"), vec![i]);
                m.insert(format!("{k}.norm3.bias"), vec![i]);
                conv(m, &format!("{k}.conv_shortcut"), o, i, 1);
            }
        };
        let c = self.latent_channels;
        m.insert("latents_mean".into(), vec![c]);
        m.insert("latents_std".into(), vec![c]);
        let b = &self.block_out_channels;
        let p2 = self.patch_size * self.patch_size * self.patch_size_t;
        conv(&mut m, "encoder.conv_in", b[0], self.in_channels * p2, 3);
        for i in 0..b.len() {
            let (ci, co) = self.block_widths(i);
            let p = format!("encoder.down_blocks.{i}");
            for j in 0..self.layers_per_block[i] {
                res(&mut m, &format!("{p}.resnets.{j}"), ci, ci);
            }
            if self.spatio_temporal_scaling[i] {
                conv(&mut m, &format!("{p}.downsamplers.0"), ci, ci, 3);
            }
            if ci != co {
                res(&mut m, &format!("{p}.conv_out"), ci, co);
            }
        }
        let top = *b.last().expect("validated: at least one block");
        for j in 0..self.layers_per_block[b.len()] {
            res(&mut m, &format!("encoder.mid_block.resnets.{j}"), top, top);
        }
        conv(&mut m, "encoder.conv_out", c + 1, top, 3);
        m
    }

    /// Number of encoder parameters (the latent buffers excluded).
    pub fn num_encoder_params(&self) -> usize {
        self.param_shapes()
            .iter()
            .filter(|(k, _)| k.starts_with("encoder."))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }
}

/// A `WamError::Config` message without its `invalid config: ` prefix (for re-wrapping).
fn strip(e: WamError) -> String {
    match e {
        WamError::Config(m) => m,
        other => other.to_string(),
    }
}

/// Strict key check on shapes: every missing, mis-shaped or unexpected tensor is one line of
/// the error; `decoder.*` keys are ignored.
fn check_keys(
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
        if !expected.contains_key(k) && !k.starts_with("decoder.") {
            lines.push(format!("  unexpected: {k} {s:?}"));
        }
    }
    if lines.is_empty() {
        return Ok(());
    }
    lines.push(
        "  (check that config.json matches the weights: block_out_channels, layers_per_block, \
         spatio_temporal_scaling, latent_channels, patch_size)"
            .into(),
    );
    Err(WamError::CheckpointMismatch {
        path: source.to_string(),
        details: lines.join("\n"),
    })
}

/// Channel RMS norm without weight, computed in f32: `x / sqrt(mean_c(x²) + eps)`.
///
/// # Shapes
/// `xs [N, C, ...]` → same, same dtype.
fn rms_channels(xs: &Tensor, eps: f64) -> candle_core::Result<Tensor> {
    let dt = xs.dtype();
    let x = xs.to_dtype(DType::F32)?;
    let r = (x.sqr()?.mean_keepdim(1)? + eps)?.sqrt()?;
    x.broadcast_div(&r)?.to_dtype(dt)
}

/// Channel LayerNorm with weight and bias `[C]` (f32), computed in f32.
///
/// # Shapes
/// `xs [N, C, T, H, W]` → same, same dtype.
fn layer_norm_channels(
    xs: &Tensor,
    w: &Tensor,
    b: &Tensor,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let dt = xs.dtype();
    let c = xs.dim(1)?;
    let x = xs.to_dtype(DType::F32)?;
    let xc = x.broadcast_sub(&x.mean_keepdim(1)?)?;
    let r = (xc.sqr()?.mean_keepdim(1)? + eps)?.sqrt()?;
    let shape = (1, c, 1, 1, 1);
    xc.broadcast_div(&r)?
        .broadcast_mul(&w.reshape(shape)?)?
        .broadcast_add(&b.reshape(shape)?)?
        .to_dtype(dt)
}

/// Patchify `p×p` (temporal patch 1): output channel `c·p² + q_w·p + q_h` (the width offset is
/// the more significant one, diffusers' `permute(0, 1, 3, 7, 5, 2, 4, 6)`).
///
/// # Shapes
/// `xs [N, C, T, H, W]` → `[N, C·p², T, H/p, W/p]`.
pub fn patchify(xs: &Tensor, p: usize) -> candle_core::Result<Tensor> {
    let (n, c, t, h, w) = xs.dims5()?;
    if !h.is_multiple_of(p) || !w.is_multiple_of(p) {
        candle_core::bail!("patchify: H×W = {h}×{w} is not a multiple of the patch size {p}");
    }
    xs.reshape(vec![n, c, t, h / p, p, w / p, p])?
        .permute(vec![0, 1, 6, 4, 2, 3, 5])?
        .reshape((n, c * p * p, t, h / p, w / p))
}

/// Prepend `k − 1` copies of frame 0 along time (the causal padding).
///
/// # Shapes
/// `xs [N, C, T, H, W]` → `[N, C, T + k − 1, H, W]` (contiguous).
pub fn causal_pad(xs: &Tensor, k: usize) -> candle_core::Result<Tensor> {
    if k <= 1 {
        return Ok(xs.clone());
    }
    let (n, c, _, h, w) = xs.dims5()?;
    let first = xs
        .narrow(2, 0, 1)?
        .broadcast_as((n, c, k - 1, h, w))?
        .contiguous()?;
    Tensor::cat(&[&first, &xs.contiguous()?], 2)
}

/// `LTXVideoCausalConv3d` (cubic kernel k, stride s in t, h and w).
#[derive(Debug, Clone)]
struct CausalConv {
    /// `[O, I, k, k, k]`
    weight: Tensor,
    /// `[O, I, 1, k, k]`: the time taps summed, for 1-frame inputs.
    weight_t1: Tensor,
    bias: Tensor,
    k: usize,
    stride: usize,
}

impl CausalConv {
    fn new(
        ts: &HashMap<String, Tensor>,
        key: &str,
        stride: usize,
        dtype: DType,
    ) -> candle_core::Result<Self> {
        let get = |n: &str| {
            ts.get(&format!("{key}.conv.{n}"))
                .ok_or_else(|| candle_core::Error::Msg(format!("{key}.conv.{n} missing")))
        };
        let w = get("weight")?.to_dtype(DType::F32)?;
        let k = w.dim(2)?;
        Ok(Self {
            weight_t1: w.sum_keepdim(2)?.to_dtype(dtype)?,
            weight: w.to_dtype(dtype)?,
            bias: get("bias")?.to_dtype(dtype)?,
            k,
            stride,
        })
    }

    /// # Shapes
    /// `[N, I, T, H, W]` → `[N, O, (T − 1)/s + 1, (H − 1)/s + 1, (W − 1)/s + 1]`.
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let pad = self.k / 2;
        if xs.dim(2)? == 1 {
            // Every time tap reads frame 0.
            return conv(
                &xs.contiguous()?,
                &self.weight_t1,
                &self.bias,
                1,
                pad,
                self.stride,
            );
        }
        let xs = causal_pad(xs, self.k)?;
        conv(&xs, &self.weight, &self.bias, self.stride, pad, self.stride)
    }
}

/// [`time_taps_conv`] in the input's dtype. Candle's CPU matmul has no bf16/f16, so there a
/// half-precision conv runs on the f32 values of its half-precision input and weights (f32
/// accumulation, as a GPU half conv) and rounds the output back.
fn conv(
    xs: &Tensor,
    w: &Tensor,
    b: &Tensor,
    ts: usize,
    pad: usize,
    s: usize,
) -> candle_core::Result<Tensor> {
    let dt = xs.dtype();
    if xs.device().is_cpu() && matches!(dt, DType::BF16 | DType::F16) {
        let f = |t: &Tensor| t.to_dtype(DType::F32);
        return time_taps_conv(&f(xs)?, &f(w)?, &f(b)?, ts, pad, s)?.to_dtype(dt);
    }
    time_taps_conv(xs, w, b, ts, pad, s)
}

/// `LTXVideoResnetBlock3d` of the encoder (no time or noise terms).
#[derive(Debug, Clone)]
struct ResnetBlock {
    conv1: CausalConv,
    conv2: CausalConv,
    /// `norm3` (weight, bias, f32) and `conv_shortcut` when the widths differ.
    shortcut: Option<(Tensor, Tensor, CausalConv)>,
    eps: f64,
}

impl ResnetBlock {
    fn new(
        ts: &HashMap<String, Tensor>,
        key: &str,
        eps: f64,
        dtype: DType,
    ) -> candle_core::Result<Self> {
        let shortcut = match ts.get(&format!("{key}.norm3.weight")) {
            None => None,
            Some(w) => Some((
                w.to_dtype(DType::F32)?,
                ts[&format!("{key}.norm3.bias")].to_dtype(DType::F32)?,
                CausalConv::new(ts, &format!("{key}.conv_shortcut"), 1, dtype)?,
            )),
        };
        Ok(Self {
            conv1: CausalConv::new(ts, &format!("{key}.conv1"), 1, dtype)?,
            conv2: CausalConv::new(ts, &format!("{key}.conv2"), 1, dtype)?,
            shortcut,
            eps,
        })
    }

    /// # Shapes
    /// `[N, I, T, H, W]` → `[N, O, T, H, W]`.
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let h = self.conv1.forward(&rms_channels(xs, RMS_EPS)?.silu()?)?;
        let h = self.conv2.forward(&rms_channels(&h, RMS_EPS)?.silu()?)?;
        let s = match &self.shortcut {
            Some((w, b, conv)) => conv.forward(&layer_norm_channels(xs, w, b, self.eps)?)?,
            None => xs.clone(),
        };
        h + s
    }
}

#[derive(Debug, Clone)]
struct DownBlock {
    resnets: Vec<ResnetBlock>,
    downsampler: Option<CausalConv>,
    conv_out: Option<ResnetBlock>,
}

/// The posterior `DiagonalGaussianDistribution` of one encode.
#[derive(Debug, Clone)]
pub struct LtxPosterior {
    /// `[N, C, T', h, w]` raw (unnormalised) posterior mean, in the encoder's dtype.
    pub mean: Tensor,
    /// `[N, C, T', h, w]` log-variance clamped to [−30, 20] (one channel repeated C times), in
    /// the encoder's dtype.
    pub logvar: Tensor,
}

/// The encoder's intermediate outputs (for parity with `vae_encode`'s `intermediate.*`).
#[derive(Debug, Clone)]
pub struct LtxEncoderTrace {
    /// `[N, block_out[0], T, H/p, W/p]` after `conv_in`.
    pub conv_in: Tensor,
    /// After each down block.
    pub down_blocks: Vec<Tensor>,
    /// After the mid block.
    pub mid_block: Tensor,
    /// `[N, 2C, T', h, w]`: `conv_out`'s C means, then its log-variance channel repeated C
    /// times (unclamped), as diffusers' encoder returns it.
    pub encoder_out: Tensor,
}

/// The LTX-Video VAE encoder with the latent statistics of its checkpoint.
#[derive(Debug, Clone)]
pub struct LtxVaeEncoder {
    cfg: LtxVaeConfig,
    conv_in: CausalConv,
    down_blocks: Vec<DownBlock>,
    mid: Vec<ResnetBlock>,
    conv_out: CausalConv,
    /// `[1, C, 1, 1, 1]` f32.
    latents_mean: Tensor,
    /// `[1, C, 1, 1, 1]` f32.
    latents_std: Tensor,
    dtype: DType,
    device: Device,
}

/// The safetensors files of a diffusers VAE folder (single file or sharded index).
fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    crate::wam::diffusers::weight_files(dir, "a diffusers VAE folder")
}

impl LtxVaeEncoder {
    /// Load a diffusers VAE folder: `config.json` + `diffusion_pytorch_model.safetensors` (or
    /// the shards of `diffusion_pytorch_model.safetensors.index.json`). Only the encoder and the
    /// latent buffers are read from disk; the key check is strict ([`Self::from_tensors`]).
    pub fn from_dir(dir: &Path, device: &Device, dtype: DType) -> Result<Self> {
        use candle_nn::var_builder::SimpleBackend;
        let cfg = LtxVaeConfig::from_file(&dir.join("config.json"))?;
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
        let expected = cfg.param_shapes();
        check_keys(&expected, &shapes, &source)?;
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
        Self::build(cfg, &map, device, dtype)
    }

    /// Build from named tensors (diffusers keys). Strict: every missing or mis-shaped encoder
    /// tensor or latent buffer, and every key that is neither encoder, decoder (`decoder.*`,
    /// ignored) nor buffer, is one line of a [`WamError::CheckpointMismatch`] naming `source`.
    /// Convs run in `dtype` (f32 or bf16/f16); norms and the latent statistics stay f32.
    pub fn from_tensors(
        cfg: &LtxVaeConfig,
        tensors: &HashMap<String, Tensor>,
        source: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        cfg.validate()?;
        let shapes: BTreeMap<String, Vec<usize>> = tensors
            .iter()
            .map(|(k, t)| (k.clone(), t.dims().to_vec()))
            .collect();
        check_keys(&cfg.param_shapes(), &shapes, source)?;
        Self::build(cfg.clone(), tensors, device, dtype)
    }

    /// Build from tensors that passed the strict check.
    fn build(
        cfg: LtxVaeConfig,
        tensors: &HashMap<String, Tensor>,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        if !matches!(dtype, DType::F32 | DType::BF16 | DType::F16 | DType::F64) {
            return Err(WamError::Input(format!(
                "LTX VAE dtype {dtype:?}: use f32, bf16, f16 or f64"
            )));
        }
        let mut ts = HashMap::new();
        for k in cfg.param_shapes().keys() {
            ts.insert(
                k.clone(),
                tensors[k].to_dtype(DType::F32)?.to_device(device)?,
            );
        }
        let eps = cfg.resnet_norm_eps;
        let mut down_blocks = vec![];
        for i in 0..cfg.block_out_channels.len() {
            let p = format!("encoder.down_blocks.{i}");
            let (ci, co) = cfg.block_widths(i);
            let resnets = (0..cfg.layers_per_block[i])
                .map(|j| ResnetBlock::new(&ts, &format!("{p}.resnets.{j}"), eps, dtype))
                .collect::<candle_core::Result<_>>()?;
            let downsampler = if cfg.spatio_temporal_scaling[i] {
                Some(CausalConv::new(
                    &ts,
                    &format!("{p}.downsamplers.0"),
                    2,
                    dtype,
                )?)
            } else {
                None
            };
            let conv_out = if ci != co {
                Some(ResnetBlock::new(&ts, &format!("{p}.conv_out"), eps, dtype)?)
            } else {
                None
            };
            down_blocks.push(DownBlock {
                resnets,
                downsampler,
                conv_out,
            });
        }
        let mid = (0..cfg.layers_per_block[cfg.block_out_channels.len()])
            .map(|j| ResnetBlock::new(&ts, &format!("encoder.mid_block.resnets.{j}"), eps, dtype))
            .collect::<candle_core::Result<_>>()?;
        let c = cfg.latent_channels;
        let stat = |k: &str| ts[k].reshape((1, c, 1, 1, 1));
        Ok(Self {
            conv_in: CausalConv::new(&ts, "encoder.conv_in", 1, dtype)?,
            conv_out: CausalConv::new(&ts, "encoder.conv_out", 1, dtype)?,
            down_blocks,
            mid,
            latents_mean: stat("latents_mean")?,
            latents_std: stat("latents_std")?,
            cfg,
            dtype,
            device: device.clone(),
        })
    }

    /// The config.
    pub fn config(&self) -> &LtxVaeConfig {
        &self.cfg
    }

    /// The compute dtype of the convs (and of [`LtxPosterior`]).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The checkpoint's `latents_mean` and `latents_std`, `[C]` each, f32.
    pub fn latent_stats(&self) -> Result<(Tensor, Tensor)> {
        Ok((
            self.latents_mean.flatten_all()?,
            self.latents_std.flatten_all()?,
        ))
    }

    /// Check a clip and return its latent grid.
    fn check_video(&self, video: &Tensor) -> Result<(usize, usize, usize)> {
        let dims = video.dims();
        if dims.len() != 5 || dims[1] != self.cfg.in_channels {
            return Err(WamError::Input(format!(
                "LTX VAE input must be [N, {}, T, H, W] pixels in [-1, 1], got {dims:?}",
                self.cfg.in_channels
            )));
        }
        if dims[0] == 0 {
            return Err(WamError::Input("LTX VAE input has batch 0".into()));
        }
        self.cfg.latent_grid(dims[2], dims[3], dims[4])
    }

    /// Encode and keep the intermediate outputs.
    ///
    /// # Shapes
    /// `video [N, 3, T, H, W]` in [−1, 1] (any float dtype; cast to the encoder's), `T = 1 + 8k`
    /// and `H, W` multiples of 32 at 0.9.0 ([`LtxVaeConfig::latent_grid`]) → posterior
    /// `[N, C, T', H/32, W/32]` with `T' = 1 + (T − 1)/8`, and the trace.
    pub fn encode_traced(&self, video: &Tensor) -> Result<(LtxPosterior, LtxEncoderTrace)> {
        self.check_video(video)?;
        let x = video.to_device(&self.device)?.to_dtype(self.dtype)?;
        let x = patchify(&x, self.cfg.patch_size)?;
        let conv_in = self.conv_in.forward(&x)?;
        let mut x = conv_in.clone();
        let mut down = vec![];
        for b in &self.down_blocks {
            for r in &b.resnets {
                x = r.forward(&x)?;
            }
            if let Some(d) = &b.downsampler {
                x = d.forward(&x)?;
            }
            if let Some(c) = &b.conv_out {
                x = c.forward(&x)?;
            }
            down.push(x.clone());
        }
        for r in &self.mid {
            x = r.forward(&x)?;
        }
        let mid_block = x.clone();
        let out = self.conv_out.forward(&rms_channels(&x, RMS_EPS)?.silu()?)?;
        let c = self.cfg.latent_channels;
        let (n, _, t, h, w) = out.dims5()?;
        let mean = out.narrow(1, 0, c)?.contiguous()?;
        let lv = out.narrow(1, c, 1)?.broadcast_as((n, c, t, h, w))?;
        let encoder_out = Tensor::cat(&[&mean, &lv.contiguous()?], 1)?;
        let logvar = lv
            .to_dtype(DType::F32)?
            .clamp(LOGVAR_RANGE.0, LOGVAR_RANGE.1)?
            .to_dtype(self.dtype)?
            .contiguous()?;
        Ok((
            LtxPosterior { mean, logvar },
            LtxEncoderTrace {
                conv_in,
                down_blocks: down,
                mid_block,
                encoder_out,
            },
        ))
    }

    /// Encode a clip to its posterior (`AutoencoderKLLTXVideo.encode(x).latent_dist`).
    ///
    /// # Shapes
    /// `video [N, 3, T, H, W]` in [−1, 1], `T = 1 + 8k`, `H, W` multiples of 32 (at 0.9.0)
    /// → `mean`, `logvar` `[N, C, 1 + (T − 1)/8, H/32, W/32]`.
    pub fn encode(&self, video: &Tensor) -> Result<LtxPosterior> {
        Ok(self.encode_traced(video)?.0)
    }

    /// GE-Act's normalisation `(z − latents_mean)·scaling_factor / latents_std`, computed in
    /// f32, returned in `z`'s dtype.
    ///
    /// # Shapes
    /// `z [N, C, T', h, w]` → same.
    pub fn normalize(&self, z: &Tensor) -> Result<Tensor> {
        let dims = z.dims();
        if dims.len() != 5 || dims[1] != self.cfg.latent_channels {
            return Err(WamError::Input(format!(
                "latents must be [N, {}, T', h, w], got {dims:?}",
                self.cfg.latent_channels
            )));
        }
        let dt = z.dtype();
        let zf = z.to_device(&self.device)?.to_dtype(DType::F32)?;
        let y = (zf.broadcast_sub(&self.latents_mean)? * self.cfg.scaling_factor)?
            .broadcast_div(&self.latents_std)?;
        Ok(y.to_dtype(dt)?)
    }

    /// A posterior sample `mean + exp(logvar/2)·noise` (unnormalised; training's
    /// `latent_dist.sample()` with the `randn` draw passed in), computed in f32, returned in
    /// the posterior's dtype.
    ///
    /// # Shapes
    /// `noise [N, C, T', h, w]` (the posterior's shape) → same.
    pub fn sample(&self, posterior: &LtxPosterior, noise: &Tensor) -> Result<Tensor> {
        if noise.dims() != posterior.mean.dims() {
            return Err(WamError::Input(format!(
                "sample noise has shape {:?}, the posterior {:?}",
                noise.dims(),
                posterior.mean.dims()
            )));
        }
        let f = |t: &Tensor| t.to_device(&self.device)?.to_dtype(DType::F32);
        let std = (f(&posterior.logvar)? * 0.5)?.exp()?;
        let y = (f(&posterior.mean)? + std.mul(&f(noise)?)?)?;
        Ok(y.to_dtype(posterior.mean.dtype())?)
    }

    /// Encode N single frames, each as its own 1-frame clip, to normalised posterior means
    /// (GE-Act's memory frames at inference: `sample_mode="argmax"`, then [`Self::normalize`]).
    ///
    /// # Shapes
    /// `frames [N, 3, H, W]` in [−1, 1], `H, W` multiples of 32 (at 0.9.0) →
    /// `[N, C, 1, H/32, W/32]` in the encoder's dtype.
    pub fn encode_frames_normalized_mean(&self, frames: &Tensor) -> Result<Tensor> {
        if frames.rank() != 4 {
            return Err(WamError::Input(format!(
                "frames must be [N, {}, H, W], got {:?}",
                self.cfg.in_channels,
                frames.dims()
            )));
        }
        let post = self.encode(&frames.unsqueeze(2)?)?;
        self.normalize(&post.mean)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> LtxVaeConfig {
        LtxVaeConfig {
            latent_channels: 4,
            block_out_channels: vec![4, 8],
            layers_per_block: vec![1, 1, 1],
            spatio_temporal_scaling: vec![true, false],
            patch_size: 2,
            ..LtxVaeConfig::ltx_0_9_0()
        }
    }

    #[test]
    fn patchify_puts_the_width_offset_first() {
        // x[0, c, 0, y, x] = 1000c + 10y + x on a 2-channel 4×4 frame, patch 2.
        let v: Vec<f32> = (0..2)
            .flat_map(|c| {
                (0..4).flat_map(move |y| (0..4).map(move |x| (1000 * c + 10 * y + x) as f32))
            })
            .collect();
        let t = Tensor::from_vec(v, (1, 2, 1, 4, 4), &Device::Cpu).unwrap();
        let p = patchify(&t, 2).unwrap();
        assert_eq!(p.dims(), &[1, 8, 1, 2, 2]);
        let p = p.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for c in 0..2 {
            for qw in 0..2 {
                for qh in 0..2 {
                    for i in 0..2 {
                        for j in 0..2 {
                            let ch = c * 4 + qw * 2 + qh;
                            let got = p[(ch * 2 + i) * 2 + j];
                            let want = (1000 * c + 10 * (2 * i + qh) + (2 * j + qw)) as f32;
                            assert_eq!(got, want, "c {c} q_w {qw} q_h {qh} at ({i}, {j})");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn causal_padding_replicates_frame_zero() {
        let t = Tensor::arange(0f32, 12., &Device::Cpu)
            .unwrap()
            .reshape((1, 1, 3, 2, 2))
            .unwrap();
        let p = causal_pad(&t, 3).unwrap();
        assert_eq!(p.dims(), &[1, 1, 5, 2, 2]);
        let f = |i: usize| {
            p.narrow(2, i, 1)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        for i in 0..3 {
            assert_eq!(
                f(i),
                vec![0., 1., 2., 3.],
                "pad frame {i} is a copy of frame 0"
            );
        }
        assert_eq!(f(3), vec![4., 5., 6., 7.]);
        assert_eq!(f(4), vec![8., 9., 10., 11.]);
    }

    /// A 1-frame clip takes the summed-taps kernel; it must equal the padded 3-tap conv.
    #[test]
    fn one_frame_conv_equals_padded_three_tap_conv() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f32, 1., (3, 2, 3, 3, 3), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 3, &dev).unwrap();
        let ts: HashMap<String, Tensor> = [
            ("c.conv.weight".to_string(), w.clone()),
            ("c.conv.bias".to_string(), b.clone()),
        ]
        .into();
        let x = Tensor::randn(0f32, 1., (2, 2, 1, 6, 5), &dev).unwrap();
        for stride in [1, 2] {
            let conv = CausalConv::new(&ts, "c", stride, DType::F32).unwrap();
            let got = conv.forward(&x).unwrap();
            let want =
                time_taps_conv(&causal_pad(&x, 3).unwrap(), &w, &b, stride, 1, stride).unwrap();
            assert_eq!(got.dims(), want.dims());
            let d = (got - want)
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap();
            assert!(d.to_scalar::<f32>().unwrap() < 1e-4);
        }
    }

    #[test]
    fn config_accepts_decoder_keys_and_validates_the_encoder() {
        let js = r#"{"_class_name": "AutoencoderKLLTXVideo", "decoder_causal": false,
            "latent_channels": 16, "block_out_channels": [8, 8, 16, 16],
            "layers_per_block": [1, 1, 1, 1, 1], "decoder_inject_noise": [false]}"#;
        let c: LtxVaeConfig = serde_json::from_str(js).unwrap();
        c.validate().unwrap();
        assert_eq!(c.spatio_temporal_scaling, vec![true, true, true, false]);
        assert_eq!((c.temporal_factor(), c.spatial_factor()), (8, 32));
        let cases: Vec<(LtxVaeConfig, &str)> = vec![
            (
                LtxVaeConfig {
                    layers_per_block: vec![1, 1],
                    ..c.clone()
                },
                "layers_per_block = [1, 1]",
            ),
            (
                LtxVaeConfig {
                    spatio_temporal_scaling: vec![true],
                    ..c.clone()
                },
                "spatio_temporal_scaling = [true]",
            ),
            (
                LtxVaeConfig {
                    patch_size_t: 2,
                    ..c.clone()
                },
                "patch_size_t = 2",
            ),
            (
                LtxVaeConfig {
                    encoder_causal: false,
                    ..c.clone()
                },
                "encoder_causal = false",
            ),
            (
                LtxVaeConfig {
                    block_out_channels: vec![],
                    ..c.clone()
                },
                "block_out_channels = []",
            ),
            (
                LtxVaeConfig {
                    latent_channels: 0,
                    ..c.clone()
                },
                "latent_channels = 0",
            ),
            (
                LtxVaeConfig {
                    latent_log_var: Some("per_channel".into()),
                    ..c.clone()
                },
                "latent_log_var = \"per_channel\"",
            ),
            (
                LtxVaeConfig {
                    downsample_type: Some(vec!["spatial".into(); 4]),
                    ..c.clone()
                },
                "downsample_type",
            ),
        ];
        for (cfg, want) in cases {
            let e = cfg.validate().unwrap_err().to_string();
            assert!(e.contains(want), "{want:?} not in {e:?}");
        }
    }

    #[test]
    fn latent_grid_names_the_constraint() {
        let c = LtxVaeConfig::ltx_0_9_0();
        assert_eq!(c.latent_grid(1, 256, 256).unwrap(), (1, 8, 8));
        assert_eq!(c.latent_grid(9, 192, 256).unwrap(), (2, 6, 8));
        for (t, h, w) in [(2, 256, 256), (9, 250, 256), (9, 256, 0)] {
            let e = c.latent_grid(t, h, w).unwrap_err().to_string();
            assert!(
                e.contains("T = 1 + 8·k") && e.contains("multiples of 32"),
                "{e}"
            );
        }
        let e = tiny().latent_grid(2, 4, 4).unwrap_err().to_string();
        assert!(
            e.contains("T = 1 + 2·k") && e.contains("multiples of 4"),
            "{e}"
        );
    }

    /// A random tiny encoder runs on 1-frame and 3-frame clips with the expected shapes, and the
    /// strict check names missing, mis-shaped and unexpected keys (decoder keys are ignored).
    #[test]
    fn tiny_encoder_shapes_and_strict_keys() {
        let dev = Device::Cpu;
        let cfg = tiny();
        let mut ts: HashMap<String, Tensor> = cfg
            .param_shapes()
            .into_iter()
            .map(|(k, s)| {
                let t = Tensor::randn(0f32, 0.1, s.as_slice(), &dev).unwrap();
                (k, t)
            })
            .collect();
        ts.insert(
            "latents_std".into(),
            Tensor::ones(4, DType::F32, &dev).unwrap(),
        );
        ts.insert(
            "decoder.conv_in.conv.weight".into(),
            Tensor::zeros(3, DType::F32, &dev).unwrap(),
        );
        let enc = LtxVaeEncoder::from_tensors(&cfg, &ts, "tiny", &dev, DType::F32).unwrap();
        let p = enc
            .encode(&Tensor::zeros((2, 3, 3, 8, 12), DType::F32, &dev).unwrap())
            .unwrap();
        assert_eq!(p.mean.dims(), &[2, 4, 2, 2, 3]);
        assert_eq!(p.logvar.dims(), &[2, 4, 2, 2, 3]);
        let f = enc
            .encode_frames_normalized_mean(&Tensor::zeros((3, 3, 8, 4), DType::F32, &dev).unwrap())
            .unwrap();
        assert_eq!(f.dims(), &[3, 4, 1, 2, 1]);
        let e = enc.encode(&Tensor::zeros((1, 3, 2, 8, 8), DType::F32, &dev).unwrap());
        assert!(e.unwrap_err().to_string().contains("T×H×W = 2×8×8"));

        ts.remove("encoder.conv_in.conv.bias");
        ts.insert(
            "encoder.conv_out.conv.weight".into(),
            Tensor::zeros((4, 8, 3, 3, 3), DType::F32, &dev).unwrap(),
        );
        ts.insert(
            "encoder.extra".into(),
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
        );
        let e = LtxVaeEncoder::from_tensors(&cfg, &ts, "tiny", &dev, DType::F32)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing: encoder.conv_in.conv.bias [4]"), "{e}");
        assert!(e.contains("mis-shaped: encoder.conv_out.conv.weight is [4, 8, 3, 3, 3], the config expects [5, 8, 3, 3, 3]"), "{e}");
        assert!(e.contains("unexpected: encoder.extra [1]"), "{e}");
        assert!(!e.contains("decoder."), "{e}");
    }
}
