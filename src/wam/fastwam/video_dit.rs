//! The video expert: Wan2.2 TI2V-5B DiT (`wan_video_dit.py::WanVideoDiT`), keys under
//! `mot.mixtures.video.`: `patch_embedding`, `text_embedding.{0,2}`, `time_embedding.{0,2}`,
//! `time_projection.1`, `blocks.{i}`, `head.{modulation,head}`.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::block::{DitBlock, GroupedMod};
use super::config::{rope_3d_split, VideoDitConfig};
use crate::nn::{
    gelu_tanh, layer_norm, rope::inv_freqs, sinusoidal_embedding, Linear, RopeFactors,
};

/// A token stream entering the MoT layers.
#[derive(Debug, Clone)]
pub struct StreamState {
    /// `[B, S, D]` residual stream.
    pub xs: Tensor,
    /// Per-group time modulation, groups `[B, 6, D]`.
    pub t_mod: GroupedMod,
    /// `[B, L', D]` the expert's embedded context (text + proprio token).
    pub ctx: Tensor,
    /// RoPE factors of the S tokens.
    pub rope: RopeFactors,
}

/// The video stream after `pre_dit`, plus what the head needs.
#[derive(Debug, Clone)]
pub struct VideoStream {
    /// The stream.
    pub state: StreamState,
    /// Per-group time embedding `t`, groups `[B, 1, D]` (the head's modulation input).
    pub t: GroupedMod,
    /// Latent grid after patchify `(F, h, w)`.
    pub grid: (usize, usize, usize),
}

/// Linear → SiLU/GELU-tanh → Linear, keys `{0,2}`.
#[derive(Debug, Clone)]
pub(crate) struct Mlp2 {
    l0: Linear,
    l2: Linear,
    gelu: bool,
}

impl Mlp2 {
    pub(crate) fn new(vb: VarBuilder, i: usize, d: usize, gelu: bool) -> Result<Self> {
        Ok(Self {
            l0: Linear::new(vb.pp("0"), i, d, true)?,
            l2: Linear::new(vb.pp("2"), d, d, true)?,
            gelu,
        })
    }
    /// `[.., i]` → `[.., d]`.
    pub(crate) fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let h = self.l0.forward(xs)?;
        let h = if self.gelu { gelu_tanh(&h)? } else { h.silu()? };
        self.l2.forward(&h)
    }
}

/// Wan2.2 TI2V video DiT.
#[derive(Debug, Clone)]
pub struct VideoDit {
    patch_embedding: Linear,
    text_embedding: Mlp2,
    time_embedding: Mlp2,
    time_projection: Linear,
    /// The blocks (run jointly with the action expert by the MoT).
    pub blocks: Vec<DitBlock>,
    head_modulation: Tensor,
    head: Linear,
    cfg: VideoDitConfig,
}

impl VideoDit {
    /// Read the video expert under `vb` (= `mot.mixtures.video`).
    pub fn new(vb: VarBuilder, cfg: &VideoDitConfig) -> Result<Self> {
        let (dv, c) = (cfg.hidden_dim, cfg.in_dim);
        let att = cfg.num_heads * cfg.attn_head_dim;
        let pw = vb.pp("patch_embedding").get((dv, c, 1, 2, 2), "weight")?;
        let pb = vb.pp("patch_embedding").get(dv, "bias")?;
        // Conv3d k=stride=(1,2,2) == linear on the patch flattened as (c, kh, kw).
        let patch_embedding = Linear::from_tensors(pw.reshape((dv, c * 4))?, Some(pb));
        let blocks = (0..cfg.num_layers)
            .map(|i| {
                DitBlock::new(
                    vb.pp("blocks").pp(i),
                    dv,
                    att,
                    cfg.ffn_dim,
                    cfg.num_heads,
                    cfg.eps,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            patch_embedding,
            text_embedding: Mlp2::new(vb.pp("text_embedding"), cfg.text_dim, dv, true)?,
            time_embedding: Mlp2::new(vb.pp("time_embedding"), cfg.freq_dim, dv, false)?,
            time_projection: Linear::new(vb.pp("time_projection.1"), dv, 6 * dv, true)?,
            blocks,
            head_modulation: vb.pp("head").get((1, 2, dv), "modulation")?,
            head: Linear::new(vb.pp("head.head"), dv, cfg.out_dim * 4, true)?,
            cfg: cfg.clone(),
        })
    }

    /// 3-D RoPE factors for an `(F, h, w)` grid, tokens `(f, i, j)` row-major: the concatenation
    /// `[F_t[f] (d_f/2), F_h[i] (d_h/2), F_w[j] (d_w/2)]`.
    pub fn rope_3d(
        &self,
        grid: (usize, usize, usize),
        dtype: DType,
        dev: &Device,
    ) -> Result<RopeFactors> {
        let dh = self.cfg.attn_head_dim;
        let (df, dhh, dw) =
            rope_3d_split(dh).map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let (ff, fh, fw) = (inv_freqs(df, 1e4), inv_freqs(dhh, 1e4), inv_freqs(dw, 1e4));
        let n = dh / 2;
        let (nf, nh, nw) = grid;
        let mut angles = Vec::with_capacity(nf * nh * nw * n);
        for f in 0..nf {
            for i in 0..nh {
                for j in 0..nw {
                    angles.extend(ff.iter().map(|x| f as f64 * x));
                    angles.extend(fh.iter().map(|x| i as f64 * x));
                    angles.extend(fw.iter().map(|x| j as f64 * x));
                }
            }
        }
        RopeFactors::from_angles(&angles, nf * nh * nw, n, dtype, dev)
    }

    /// `pre_dit`: per-token timesteps (frame 0 at 0), patch embedding, context embedding, RoPE.
    ///
    /// # Shapes
    /// `latents [B, C, F, H, W]`, `timestep` B values, `context [B, L', Dt]` → stream
    /// `xs [B, F·h·w, Dv]`, `ctx [B, L', Dv]`, `t_mod` groups `[B, 6, Dv]` (frame 0, frames ≥ 1).
    pub fn pre_dit(
        &self,
        latents: &Tensor,
        timestep: &[f32],
        context: &Tensor,
    ) -> Result<VideoStream> {
        let (b, c, f, hh, ww) = latents.dims5()?;
        if !hh.is_multiple_of(2)
            || !ww.is_multiple_of(2)
            || c != self.cfg.in_dim
            || timestep.len() != b
        {
            candle_core::bail!(
                "video latents [{b}, {c}, {f}, {hh}, {ww}] need {} channels and even H, W, and {b} timesteps (got {})",
                self.cfg.in_dim,
                timestep.len()
            );
        }
        let (h, w) = (hh / 2, ww / 2);
        let (dtype, dev) = (latents.dtype(), latents.device());
        let tpf = h * w;
        // patches flattened as (c, kh, kw), tokens (f, i, j) row-major
        let patches = latents
            .reshape(vec![b, c, f, h, 2, w, 2])?
            .permute(vec![0, 2, 3, 5, 1, 4, 6])?
            .reshape((b, f * tpf, c * 4))?; // [B, Sv, 4C]
        let xs = self.patch_embedding.forward(&patches)?; // [B, Sv, Dv]
                                                          // two timestep values per sample: 0 for frame 0, timestep[b] for frames >= 1
        let mut pos: Vec<f64> = vec![0.0; b];
        pos.extend(timestep.iter().map(|&t| t as f64));
        let sin = sinusoidal_embedding(self.cfg.freq_dim, &pos, dtype, dev)?; // [2B, fd]
        let t = self.time_embedding.forward(&sin)?; // [2B, Dv]
        let dv = self.cfg.hidden_dim;
        let t_mod = self
            .time_projection
            .forward(&t.silu()?)?
            .reshape((2 * b, 6, dv))?;
        let t = t.unsqueeze(1)?; // [2B, 1, Dv]
        let rest = (f - 1) * tpf;
        let t_mod = GroupedMod::new(vec![
            (tpf, t_mod.narrow(0, 0, b)?),
            (rest, t_mod.narrow(0, b, b)?),
        ]);
        let t = GroupedMod::new(vec![(tpf, t.narrow(0, 0, b)?), (rest, t.narrow(0, b, b)?)]);
        let ctx = self.text_embedding.forward(context)?; // [B, L', Dv]
        let rope = self.rope_3d((f, h, w), dtype, dev)?;
        Ok(VideoStream {
            state: StreamState {
                xs,
                t_mod,
                ctx,
                rope,
            },
            t,
            grid: (f, h, w),
        })
    }

    /// `post_dit`: modulated head (shift/scale = `head.modulation + t`, per token) and unpatchify
    /// (each token's outputs laid out `(ph, pw, c)` with c fastest).
    ///
    /// # Shapes
    /// `xs [B, F·h·w, Dv]` → `[B, C_out, F, 2h, 2w]`.
    pub fn post_dit(
        &self,
        xs: &Tensor,
        t: &GroupedMod,
        grid: (usize, usize, usize),
    ) -> Result<Tensor> {
        let (b, _, _) = xs.dims3()?;
        let m = t.add_param(&self.head_modulation)?; // groups [B, 2, Dv]
        let h = m.modulate(&layer_norm(xs, None, None, self.cfg.eps)?, 0, 1)?;
        let out = self.head.forward(&h)?; // [B, Sv, 4C]
        let (f, hh, ww) = grid;
        let c = self.cfg.out_dim;
        out.reshape(vec![b, f, hh, ww, 2, 2, c])?
            .permute(vec![0, 6, 1, 2, 4, 3, 5])?
            .reshape((b, c, f, hh * 2, ww * 2))
    }

    /// Embed a context `[B, L', Dt]` → `[B, L', Dv]`.
    pub fn embed_context(&self, context: &Tensor) -> Result<Tensor> {
        self.text_embedding.forward(context)
    }

    /// The config.
    pub fn config(&self) -> &VideoDitConfig {
        &self.cfg
    }
}
