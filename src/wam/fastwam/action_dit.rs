//! The action expert (`action_dit.py::ActionDiT`), keys under `mot.mixtures.action.`:
//! `action_encoder`, `text_embedding.{0,2}`, `time_embedding.{0,2}`, `time_projection.1`,
//! `blocks.{i}` (q/k/v widen Da → A = nh·dh), `head` (a bare Linear: no norm, no modulation).

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use super::block::{DitBlock, GroupedMod};
use super::config::ActionDitConfig;
use super::video_dit::{Mlp2, StreamState};
use crate::nn::{sinusoidal_embedding, Linear, RopeFactors};
use crate::wam::ExtraActionTokens;

/// The action expert.
#[derive(Debug, Clone)]
pub struct ActionDit {
    action_encoder: Linear,
    text_embedding: Mlp2,
    time_embedding: Mlp2,
    time_projection: Linear,
    /// The blocks (run jointly with the video expert by the MoT).
    pub blocks: Vec<DitBlock>,
    head: Linear,
    cfg: ActionDitConfig,
}

impl ActionDit {
    /// Read the action expert under `vb` (= `mot.mixtures.action`) with attention width `attn_dim`.
    pub fn new(vb: VarBuilder, cfg: &ActionDitConfig) -> Result<Self> {
        let da = cfg.hidden_dim;
        let att = cfg.num_heads * cfg.attn_head_dim;
        let blocks = DitBlock::stack(
            &vb,
            cfg.num_layers,
            da,
            att,
            cfg.ffn_dim,
            cfg.num_heads,
            cfg.eps,
        )?;
        Ok(Self {
            action_encoder: Linear::new(vb.pp("action_encoder"), cfg.action_dim, da, true)?,
            text_embedding: Mlp2::new(vb.pp("text_embedding"), cfg.text_dim, da, true)?,
            time_embedding: Mlp2::new(vb.pp("time_embedding"), cfg.freq_dim, da, false)?,
            time_projection: Linear::new(vb.pp("time_projection.1"), da, 6 * da, true)?,
            blocks,
            head: Linear::new(vb.pp("head"), da, cfg.action_dim, true)?,
            cfg: cfg.clone(),
        })
    }

    /// 1-D RoPE over the full head dim for the action stream: extra tokens at their own positions
    /// (`None` = identity), then actions at 0..T−1 (same angle origin as the video's frame 0).
    pub fn rope(
        &self,
        extra_positions: &[Option<f64>],
        horizon: usize,
        dtype: DType,
        dev: &Device,
    ) -> Result<RopeFactors> {
        let mut pos: Vec<Option<f64>> = extra_positions.to_vec();
        pos.extend((0..horizon).map(|i| Some(i as f64)));
        RopeFactors::from_positions_1d(&pos, self.cfg.attn_head_dim, 1e4, dtype, dev)
    }

    /// Time embedding of per-sample timesteps: `(t [B, Da], t_mod [B, 6, Da])`.
    pub fn time(&self, timestep: &[f32], dtype: DType, dev: &Device) -> Result<(Tensor, Tensor)> {
        let pos: Vec<f64> = timestep.iter().map(|&t| t as f64).collect();
        let sin = sinusoidal_embedding(self.cfg.freq_dim, &pos, dtype, dev)?;
        let t = self.time_embedding.forward(&sin)?; // [B, Da]
        let t_mod = self.time_projection.forward(&t.silu()?)?.reshape((
            timestep.len(),
            6,
            self.cfg.hidden_dim,
        ))?;
        Ok((t, t_mod))
    }

    /// `pre_dit` with optional extra tokens prepended after `action_encoder`; they share the
    /// per-sample modulation and the context.
    ///
    /// # Shapes
    /// `actions [B, T, a]`, `timestep` B values, `context [B, L', Dt]`, extra `[B or 1, K, Da]`
    /// → stream `xs [B, K+T, Da]`, `ctx [B, L', Da]`, one `t_mod` group `[B, 6, Da]`.
    pub fn pre_dit(
        &self,
        actions: &Tensor,
        timestep: &[f32],
        context: &Tensor,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<StreamState> {
        let ctx = self.text_embedding.forward(context)?;
        self.pre_dit_embedded(actions, timestep, ctx, extra)
    }

    /// [`Self::pre_dit`] with the context already embedded (`ctx [B, L', Da]`, from
    /// [`Self::embed_context`]), so the sampler embeds it once.
    pub fn pre_dit_embedded(
        &self,
        actions: &Tensor,
        timestep: &[f32],
        ctx: Tensor,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<StreamState> {
        let (b, t, _) = actions.dims3()?;
        let (dtype, dev) = (actions.dtype(), actions.device());
        let tokens = self.action_encoder.forward(actions)?; // [B, T, Da]
        let (xs, positions) = match extra {
            Some(e) if !e.is_empty() => {
                let q = e.tokens.to_dtype(dtype)?;
                let q = q.broadcast_as((b, e.len(), self.cfg.hidden_dim))?;
                (Tensor::cat(&[&q, &tokens], 1)?, e.positions.clone())
            }
            _ => (tokens, vec![]),
        };
        let (_, t_mod) = self.time(timestep, dtype, dev)?;
        let t_mod = GroupedMod::new(vec![(xs.dim(1)?, t_mod)]);
        let rope = self.rope(&positions, t, dtype, dev)?;
        Ok(StreamState {
            xs,
            t_mod,
            ctx,
            rope,
        })
    }

    /// Embed a context `[B, L', Dt]` → `[B, L', Da]`.
    pub fn embed_context(&self, context: &Tensor) -> Result<Tensor> {
        self.text_embedding.forward(context)
    }

    /// `post_dit = head(tokens)`.
    ///
    /// # Shapes
    /// `xs [B, T, Da]` → `[B, T, a]`.
    pub fn post_dit(&self, xs: &Tensor) -> Result<Tensor> {
        self.head.forward(xs)
    }

    /// The config.
    pub fn config(&self) -> &ActionDitConfig {
        &self.cfg
    }
}
