//! The Wan2.2 VAE **encoder** (`wan_video_vae.py::WanVideoVAE38` / `VideoVAE38_` /
//! `Encoder3d_38`) with FastWAM's latent normalisation. Frozen: inference only, so it may use
//! an im2col + GEMM conv2d (the causal conv3d is built from per-time-tap 2-D convolutions).
//!
//! Keys (`model.` prefix as in the reference state dict; the raw `Wan2.2_VAE.safetensors` lacks
//! it): `model.encoder.conv1`, `model.encoder.downsamples.{i}.downsamples.{j}` (ResidualBlock
//! `residual.{0,2,3,6}` + `shortcut`, Resample `resample.1` + `time_conv`),
//! `model.encoder.middle.{0,1,2}`, `model.encoder.head.{0,2}`, `model.conv1`.
//!
//! The reference encodes frame 0 alone, then chunks of 4 frames with feature caches; this file
//! runs the equivalent whole-sequence pass (ARCHITECTURE §10): every causal conv zero-pads the
//! front of the whole sequence, `downsample3d` passes frame 0 through and then runs a stride-2
//! valid time conv over the full sequence, `AvgDown3D` zero-pads the front.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::nn::conv::{conv2d_gemm, time_taps_conv};
use crate::wam::fastwam::checkpoint::check_strict;
use crate::wam::WamError;

/// `WanVideoVAE38.mean` (48 channels).
pub const LATENTS_MEAN: [f32; 48] = [
    -0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813,
    0.0891, 0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108,
    -0.2158, 0.2502, -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313,
    -0.1649, 0.0117, 0.0723, -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944,
    0.3573, -0.0548, -0.1681, -0.0667,
];

/// `WanVideoVAE38.std` (48 channels); encode multiplies by `1/std`.
pub const LATENTS_STD: [f32; 48] = [
    0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
    0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
    0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
    0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744,
];

fn d_dim() -> usize {
    160
}
fn d_z() -> usize {
    48
}
fn d_mult() -> Vec<usize> {
    vec![1, 2, 4, 4]
}
fn d_res() -> usize {
    2
}
fn d_tdown() -> Vec<bool> {
    vec![false, true, true]
}

/// Encoder config (`VideoVAE38_` constructor arguments); defaults are Wan2.2's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    /// Base width d (real 160).
    #[serde(default = "d_dim")]
    pub dim: usize,
    /// Latent channels (48).
    #[serde(default = "d_z")]
    pub z_dim: usize,
    /// Width multipliers per stage.
    #[serde(default = "d_mult")]
    pub dim_mult: Vec<usize>,
    /// Residual blocks per stage.
    #[serde(default = "d_res")]
    pub num_res_blocks: usize,
    /// Temporal downsampling per stage (all but the last stage).
    #[serde(default = "d_tdown")]
    pub temperal_downsample: Vec<bool>,
}

impl Default for VaeConfig {
    fn default() -> Self {
        Self {
            dim: d_dim(),
            z_dim: d_z(),
            dim_mult: d_mult(),
            num_res_blocks: d_res(),
            temperal_downsample: d_tdown(),
        }
    }
}

impl VaeConfig {
    fn dims(&self) -> Vec<usize> {
        let mut v = vec![self.dim];
        v.extend(self.dim_mult.iter().map(|m| m * self.dim));
        v
    }

    /// Every encoder key (with the `model.` prefix) and its shape.
    pub fn param_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let mut m = BTreeMap::new();
        let e = "model.encoder.";
        let conv =
            |m: &mut BTreeMap<String, Vec<usize>>, k: String, o: usize, i: usize, ks: &[usize]| {
                let mut s = vec![o, i];
                s.extend_from_slice(ks);
                m.insert(format!("{k}.weight"), s);
                m.insert(format!("{k}.bias"), vec![o]);
            };
        let res = |m: &mut BTreeMap<String, Vec<usize>>, k: String, i: usize, o: usize| {
            m.insert(format!("{k}.residual.0.gamma"), vec![i, 1, 1, 1]);
            conv(m, format!("{k}.residual.2"), o, i, &[3, 3, 3]);
            m.insert(format!("{k}.residual.3.gamma"), vec![o, 1, 1, 1]);
            conv(m, format!("{k}.residual.6"), o, o, &[3, 3, 3]);
            if i != o {
                conv(m, format!("{k}.shortcut"), o, i, &[1, 1, 1]);
            }
        };
        let dims = self.dims();
        conv(&mut m, format!("{e}conv1"), dims[0], 12, &[3, 3, 3]);
        let n = self.dim_mult.len();
        for s in 0..n {
            let (mut i, o) = (dims[s], dims[s + 1]);
            let p = format!("{e}downsamples.{s}.downsamples");
            for j in 0..self.num_res_blocks {
                res(&mut m, format!("{p}.{j}"), i, o);
                i = o;
            }
            if s + 1 < n {
                let j = self.num_res_blocks;
                conv(&mut m, format!("{p}.{j}.resample.1"), o, o, &[3, 3]);
                if self.temperal_downsample[s] {
                    conv(&mut m, format!("{p}.{j}.time_conv"), o, o, &[3, 1, 1]);
                }
            }
        }
        let c = dims[n];
        res(&mut m, format!("{e}middle.0"), c, c);
        m.insert(format!("{e}middle.1.norm.gamma"), vec![c, 1, 1]);
        conv(&mut m, format!("{e}middle.1.to_qkv"), 3 * c, c, &[1, 1]);
        conv(&mut m, format!("{e}middle.1.proj"), c, c, &[1, 1]);
        res(&mut m, format!("{e}middle.2"), c, c);
        m.insert(format!("{e}head.0.gamma"), vec![c, 1, 1, 1]);
        conv(&mut m, format!("{e}head.2"), 2 * self.z_dim, c, &[3, 3, 3]);
        conv(
            &mut m,
            "model.conv1".into(),
            2 * self.z_dim,
            2 * self.z_dim,
            &[1, 1, 1],
        );
        m
    }
}

/// Causal 3-D convolution: pad H, W by `p` symmetrically and time by `2p` zero frames in front,
/// then a valid conv ([`time_taps_conv`]).
#[derive(Debug, Clone)]
struct CausalConv3d {
    /// `[O, I, kt, kh, kw]`
    weight: Tensor,
    bias: Tensor,
    pad: usize,
}

impl CausalConv3d {
    fn new(vb: VarBuilder, i: usize, o: usize, k: usize) -> Result<Self> {
        Ok(Self {
            weight: vb.get((o, i, k, k, k), "weight")?,
            bias: vb.get(o, "bias")?,
            pad: k / 2,
        })
    }

    /// `[B, I, T, H, W]` → `[B, O, T, H, W]`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = if self.pad > 0 {
            xs.pad_with_zeros(2, 2 * self.pad, 0)?
        } else {
            xs.clone()
        };
        time_taps_conv(&xs, &self.weight, &self.bias, 1, self.pad, 1)
    }
}

/// `x / max(‖x‖₂ over channels, 1e−12) · sqrt(C) · gamma` (channel-first).
///
/// # Shapes
/// `xs [B, C, ...]`, `gamma [C, 1, ...]` → same.
fn rms_norm_cf(xs: &Tensor, gamma: &Tensor) -> Result<Tensor> {
    let c = xs.dim(1)?;
    let n = xs.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    (xs.broadcast_div(&n)? * (c as f64).sqrt())?.broadcast_mul(&gamma.unsqueeze(0)?)
}

#[derive(Debug, Clone)]
struct ResidualBlock {
    g0: Tensor,
    c2: CausalConv3d,
    g3: Tensor,
    c6: CausalConv3d,
    shortcut: Option<CausalConv3d>,
}

impl ResidualBlock {
    fn new(vb: VarBuilder, i: usize, o: usize) -> Result<Self> {
        let r = vb.pp("residual");
        Ok(Self {
            g0: r.pp("0").get((i, 1, 1, 1), "gamma")?,
            c2: CausalConv3d::new(r.pp("2"), i, o, 3)?,
            g3: r.pp("3").get((o, 1, 1, 1), "gamma")?,
            c6: CausalConv3d::new(r.pp("6"), o, o, 3)?,
            shortcut: if i != o {
                Some(CausalConv3d::new(vb.pp("shortcut"), i, o, 1)?)
            } else {
                None
            },
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let h = self.c2.forward(&rms_norm_cf(xs, &self.g0)?.silu()?)?;
        let h = self.c6.forward(&rms_norm_cf(&h, &self.g3)?.silu()?)?;
        let s = match &self.shortcut {
            Some(c) => c.forward(xs)?,
            None => xs.clone(),
        };
        h + s
    }
}

/// `Resample38` in `downsample2d` / `downsample3d` mode.
#[derive(Debug, Clone)]
struct Downsample {
    weight: Tensor,
    bias: Tensor,
    time_conv: Option<(Tensor, Tensor)>,
}

impl Downsample {
    fn new(vb: VarBuilder, c: usize, temporal: bool) -> Result<Self> {
        let r = vb.pp("resample.1");
        Ok(Self {
            weight: r.get((c, c, 3, 3), "weight")?,
            bias: r.get(c, "bias")?,
            time_conv: if temporal {
                let t = vb.pp("time_conv");
                Some((t.get((c, c, 3, 1, 1), "weight")?, t.get(c, "bias")?))
            } else {
                None
            },
        })
    }

    /// `[B, C, T, H, W]` → `[B, C, T', H/2, W/2]` with `T' = 1 + (T−1)/2` when temporal.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, c, t, h, w) = xs.dims5()?;
        let frames = xs.permute((0, 2, 1, 3, 4))?.reshape((b * t, c, h, w))?;
        let frames = frames.pad_with_zeros(2, 0, 1)?.pad_with_zeros(3, 0, 1)?;
        let y = conv2d_gemm(&frames, &self.weight, 0, 2)?;
        let y = y.broadcast_add(&self.bias.reshape((1, c, 1, 1))?)?;
        let (_, _, ho, wo) = y.dims4()?;
        let y = y
            .reshape((b, t, c, ho, wo))?
            .permute((0, 2, 1, 3, 4))?
            .contiguous()?;
        match &self.time_conv {
            None => Ok(y),
            Some((tw, tb)) => {
                let first = y.narrow(2, 0, 1)?;
                if t < 3 {
                    return Ok(first);
                }
                let rest = time_taps_conv(&y, tw, tb, 2, 0, 1)?;
                Tensor::cat(&[&first, &rest], 2)
            }
        }
    }
}

/// `AvgDown3D(Cin → Cout, ft, fs)`: zero-pad time in front to a multiple of ft, gather each
/// ft×fs×fs neighbourhood into channels (`c·f + kt·fs² + kh·fs + kw`), average groups.
///
/// # Shapes
/// `[B, Cin, T, H, W]` → `[B, Cout, ⌈T/ft⌉, H/fs, W/fs]`.
fn avg_down(xs: &Tensor, cout: usize, ft: usize, fs: usize) -> Result<Tensor> {
    let (_, cin, t, _, _) = xs.dims5()?;
    let pad = (ft - t % ft) % ft;
    let xs = if pad > 0 {
        xs.pad_with_zeros(2, pad, 0)?
    } else {
        xs.clone()
    };
    let (b, c, t, h, w) = xs.dims5()?;
    let f = ft * fs * fs;
    let g = cin * f / cout;
    let x = xs
        .reshape(vec![b, c, t / ft, ft, h / fs, fs, w / fs, fs])?
        .permute(vec![0, 1, 3, 5, 7, 2, 4, 6])?
        .reshape(vec![b, cout, g, t / ft, h / fs, w / fs])?;
    x.mean(2)
}

#[derive(Debug, Clone)]
struct AttentionBlock {
    gamma: Tensor,
    qkv_w: Tensor,
    qkv_b: Tensor,
    proj_w: Tensor,
    proj_b: Tensor,
}

impl AttentionBlock {
    fn new(vb: VarBuilder, c: usize) -> Result<Self> {
        Ok(Self {
            gamma: vb.pp("norm").get((c, 1, 1), "gamma")?,
            qkv_w: vb.pp("to_qkv").get((3 * c, c, 1, 1), "weight")?,
            qkv_b: vb.pp("to_qkv").get(3 * c, "bias")?,
            proj_w: vb.pp("proj").get((c, c, 1, 1), "weight")?,
            proj_b: vb.pp("proj").get(c, "bias")?,
        })
    }

    /// Per-frame single-head attention over H·W, plus residual. `[B, C, T, H, W]` → same.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (b, c, t, h, w) = xs.dims5()?;
        let frames = xs.permute((0, 2, 1, 3, 4))?.reshape((b * t, c, h, w))?;
        let xn = rms_norm_cf(&frames, &self.gamma)?;
        let x2 = xn.reshape((b * t, c, h * w))?.transpose(1, 2)?; // [BT, HW, C]
        let qkv = x2
            .broadcast_matmul(&self.qkv_w.reshape((3 * c, c))?.t()?)?
            .broadcast_add(&self.qkv_b)?; // [BT, HW, 3C]
        let q = qkv.narrow(2, 0, c)?.contiguous()?;
        let k = qkv.narrow(2, c, c)?.contiguous()?;
        let v = qkv.narrow(2, 2 * c, c)?.contiguous()?;
        let s = (q.matmul(&k.t()?)? / (c as f64).sqrt())?;
        let p = candle_nn::ops::softmax(&s, D::Minus1)?;
        let o = p.matmul(&v)?; // [BT, HW, C]
        let o = o
            .broadcast_matmul(&self.proj_w.reshape((c, c))?.t()?)?
            .broadcast_add(&self.proj_b)?;
        let o = o
            .transpose(1, 2)?
            .reshape((b, t, c, h, w))?
            .permute((0, 2, 1, 3, 4))?;
        xs + o
    }
}

struct Stage {
    res: Vec<ResidualBlock>,
    down: Option<Downsample>,
    cout: usize,
    ft: usize,
    fs: usize,
}

/// The Wan2.2 VAE encoder + `conv1` + latent normalisation.
pub struct WanVaeEncoder {
    conv1: CausalConv3d,
    stages: Vec<Stage>,
    middle0: ResidualBlock,
    middle1: AttentionBlock,
    middle2: ResidualBlock,
    head_gamma: Tensor,
    head_conv: CausalConv3d,
    out_conv: CausalConv3d,
    /// `[1, z, 1, 1, 1]` latent mean (Wan's [`LATENTS_MEAN`] unless replaced).
    mean: Tensor,
    /// `[1, z, 1, 1, 1]` `1/std`, rounded to f32 (Wan's [`LATENTS_STD`] unless replaced).
    inv_std: Tensor,
    z_dim: usize,
    /// Pixels per latent cell along H and W (`2·2^(stages−1)`, 16 for Wan2.2).
    scale_spatial: usize,
    /// Frames per latent frame after the first (`2^(temporal downsamples)`, 4 for Wan2.2).
    scale_temporal: usize,
}

/// The encoder's raw outputs (for parity).
#[derive(Debug, Clone)]
pub struct VaeEncodeOutput {
    /// `[B, 2z, T', h, w]` `Encoder3d_38` output.
    pub encoder_out: Tensor,
    /// `[B, 2z, T', h, w]` after `conv1` (mu = first z channels).
    pub mu_logvar: Tensor,
    /// `[B, z, T', h, w]` normalised latents `(mu − mean)/std`.
    pub latents: Tensor,
}

impl WanVaeEncoder {
    /// Build from tensors with `model.`-prefixed keys (or the raw Wan2.2_VAE file's unprefixed
    /// keys). Decoder keys (`decoder.*`, `conv2.*`) are ignored; anything else must match the
    /// encoder exactly (strict).
    pub fn from_tensors(
        cfg: &VaeConfig,
        tensors: HashMap<String, Tensor>,
        source: &str,
        device: &Device,
    ) -> crate::wam::Result<Self> {
        let mut enc = HashMap::new();
        for (k, v) in tensors {
            let k = if k.starts_with("model.") {
                k
            } else {
                format!("model.{k}")
            };
            if k.starts_with("model.decoder.") || k.starts_with("model.conv2.") {
                continue;
            }
            enc.insert(k, v.to_dtype(DType::F32)?.to_device(device)?);
        }
        check_strict(&cfg.param_shapes(), &enc, source)?;
        let vb = VarBuilder::from_tensors(enc, DType::F32, device);
        Self::new(vb, cfg).map_err(WamError::from)
    }

    fn new(vb: VarBuilder, cfg: &VaeConfig) -> Result<Self> {
        let e = vb.pp("model.encoder");
        let dims = cfg.dims();
        let n = cfg.dim_mult.len();
        let mut stages = vec![];
        for s in 0..n {
            let p = e.pp("downsamples").pp(s).pp("downsamples");
            let (mut i, o) = (dims[s], dims[s + 1]);
            let mut res = vec![];
            for j in 0..cfg.num_res_blocks {
                res.push(ResidualBlock::new(p.pp(j), i, o)?);
                i = o;
            }
            let last = s + 1 == n;
            let temporal = !last && cfg.temperal_downsample[s];
            let down = if last {
                None
            } else {
                Some(Downsample::new(p.pp(cfg.num_res_blocks), o, temporal)?)
            };
            stages.push(Stage {
                res,
                down,
                cout: o,
                ft: if temporal { 2 } else { 1 },
                fs: if last { 1 } else { 2 },
            });
        }
        let c = dims[n];
        let z2 = 2 * cfg.z_dim;
        let scale_temporal = 1 << stages.iter().filter(|s| s.ft == 2).count();
        let dev = vb.device().clone();
        let inv: Vec<f32> = LATENTS_STD.iter().map(|s| 1.0 / s).collect();
        Ok(Self {
            conv1: CausalConv3d::new(e.pp("conv1"), 12, dims[0], 3)?,
            stages,
            middle0: ResidualBlock::new(e.pp("middle.0"), c, c)?,
            middle1: AttentionBlock::new(e.pp("middle.1"), c)?,
            middle2: ResidualBlock::new(e.pp("middle.2"), c, c)?,
            head_gamma: e.pp("head.0").get((c, 1, 1, 1), "gamma")?,
            head_conv: CausalConv3d::new(e.pp("head.2"), c, z2, 3)?,
            out_conv: CausalConv3d::new(vb.pp("model.conv1"), z2, z2, 1)?,
            mean: Tensor::new(&LATENTS_MEAN, &dev)?.reshape((1, 48, 1, 1, 1))?,
            inv_std: Tensor::new(inv.as_slice(), &dev)?.reshape((1, 48, 1, 1, 1))?,
            z_dim: cfg.z_dim,
            scale_spatial: 2 << (n - 1),
            scale_temporal,
        })
    }

    /// Replace the latent statistics (Wan's [`LATENTS_MEAN`] / [`LATENTS_STD`]) by `mean` and
    /// `std`, one value per latent channel: the normalisation becomes `(μ − mean)·(1/std)` with
    /// `1/std` rounded to f32, as Wan's `scale = [mean, 1/std]` and LingBot-VA's
    /// `normalize_latents(μ, mean, 1/std)` compute it.
    pub fn with_latent_stats(mut self, mean: &[f32], std: &[f32]) -> crate::wam::Result<Self> {
        let z = self.z_dim;
        if mean.len() != z || std.len() != z {
            return Err(WamError::Config(format!(
                "latent statistics have {} means and {} stds; the VAE has z_dim {z}",
                mean.len(),
                std.len()
            )));
        }
        if let Some(i) =
            (0..z).find(|&i| !(mean[i].is_finite() && std[i] > 0.0 && std[i].is_finite()))
        {
            return Err(WamError::Config(format!(
                "latent statistics of channel {i}: mean {} std {} (a finite mean and a positive finite std are needed)",
                mean[i], std[i]
            )));
        }
        let dev = self.mean.device().clone();
        let inv: Vec<f32> = std.iter().map(|s| 1.0 / s).collect();
        self.mean = Tensor::new(mean, &dev)?.reshape((1, z, 1, 1, 1))?;
        self.inv_std = Tensor::new(inv.as_slice(), &dev)?.reshape((1, z, 1, 1, 1))?;
        Ok(self)
    }

    /// Latent channels z.
    pub fn z_dim(&self) -> usize {
        self.z_dim
    }

    /// The normalisation of a posterior mean: `(μ − mean)·(1/std)`.
    ///
    /// # Shapes
    /// `mu [B, z, T', h, w]` → same.
    pub fn normalise(&self, mu: &Tensor) -> Result<Tensor> {
        mu.broadcast_sub(&self.mean)?.broadcast_mul(&self.inv_std)
    }

    /// The posterior of an encode: mean (first z channels of `mu_logvar`) and log-variance
    /// (last z, clamped to [−30, 20] as diffusers' and Wan's `DiagonalGaussianDistribution`).
    ///
    /// # Shapes
    /// `[B, 2z, T', h, w]` → 2 × `[B, z, T', h, w]`.
    pub fn posterior(&self, out: &VaeEncodeOutput) -> Result<(Tensor, Tensor)> {
        let z = self.z_dim;
        let mu = out.mu_logvar.narrow(1, 0, z)?;
        let logvar = out.mu_logvar.narrow(1, z, z)?.clamp(-30f32, 20f32)?;
        Ok((mu, logvar))
    }

    /// Encode pixels in [−1, 1] to normalised latents (posterior mean, deterministic).
    ///
    /// # Shapes
    /// `video [B, 3, T, H, W]` with `T ≡ 1 (mod 4)`, H, W divisible by 16
    /// → latents `[B, z, 1 + (T−1)/4, H/16, W/16]` (4 and 16 are Wan2.2's factors; a config
    /// with other stages has its own).
    pub fn encode(&self, video: &Tensor) -> Result<VaeEncodeOutput> {
        let (b, c, t, h, w) = video.dims5()?;
        let (fs, ft) = (self.scale_spatial, self.scale_temporal);
        if c != 3 || t == 0 || h % fs != 0 || w % fs != 0 || (t - 1) % ft != 0 {
            candle_core::bail!(
                "VAE input [{b}, {c}, {t}, {h}, {w}] must be [B, 3, T, H, W] with T ≡ 1 (mod {ft}) and H, W divisible by {fs}"
            );
        }
        // pixel patchify 2x2: channel c*4 + r*2 + q (q = row offset, r = column offset)
        let x = video
            .to_dtype(DType::F32)?
            .reshape(vec![b, 3, t, h / 2, 2, w / 2, 2])?
            .permute(vec![0, 1, 6, 4, 2, 3, 5])?
            .reshape((b, 12, t, h / 2, w / 2))?;
        let mut x = self.conv1.forward(&x)?;
        for s in &self.stages {
            let skip = avg_down(&x, s.cout, s.ft, s.fs)?;
            for r in &s.res {
                x = r.forward(&x)?;
            }
            if let Some(d) = &s.down {
                x = d.forward(&x)?;
            }
            x = (x + skip)?;
        }
        let x = self.middle0.forward(&x)?;
        let x = self.middle1.forward(&x)?;
        let x = self.middle2.forward(&x)?;
        let encoder_out = self
            .head_conv
            .forward(&rms_norm_cf(&x, &self.head_gamma)?.silu()?)?;
        let mu_logvar = self.out_conv.forward(&encoder_out)?;
        let latents = self.normalise(&mu_logvar.narrow(1, 0, self.z_dim)?)?;
        Ok(VaeEncodeOutput {
            encoder_out,
            mu_logvar,
            latents,
        })
    }

    /// Encode one image `[B, 3, H, W]` as a 1-frame video → `[B, z, 1, H/16, W/16]`.
    pub fn encode_image(&self, image: &Tensor) -> Result<Tensor> {
        Ok(self.encode(&image.unsqueeze(2)?)?.latents)
    }
}
