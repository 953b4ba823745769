//! The GE-Act DiT: LTX-Video's multi-view video transformer (`LTXVideoTransformer3DModel`,
//! shared/geact/ARCHITECTURE.md §4) with the action expert (`models/action_patches/patches.py`,
//! §5) whose layer ℓ cross-attends to the output of video layer ℓ, the joint forward and the
//! video cache (§6). Keys are the diffusers checkpoint's (`transformer_blocks.{i}.attn1.to_q`,
//! `action_blocks.{i}.attn2.to_k`, …, §13).
//!
//! Information flows one way (video blocks never read the action stream), so the forward runs
//! the video blocks first and keeps their outputs (the cache), then the action blocks against
//! them: the same math as the reference's interleaved loop, and the same code path as sampling.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Result as CResult, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

use super::config::GeActDitConfig;
use super::tables;
use candle_core::backprop::GradStore;

use crate::nn::attention::mask_to_bias;
use crate::nn::{gelu_tanh, layer_norm, multi_head_attention, rms_norm, Linear};
use crate::wam::{check_strict, Result, WamError};

/// q/k RMSNorm ε (the `Attention` default; never passed in GE-Act).
const QK_EPS: f64 = 1e-5;
/// The text-padding bias (`(1 − m)·(−10000)`).
const TEXT_PAD_BIAS: f64 = -10000.0;

/// RoPE tables over the full attention width (pairs of adjacent channels), in float32.
#[derive(Debug, Clone)]
pub struct Rope {
    /// `[S, W]`.
    pub cos: Tensor,
    /// `[S, W]`.
    pub sin: Tensor,
}

impl Rope {
    fn new(cos: Vec<f32>, sin: Vec<f32>, s: usize, w: usize, dev: &Device) -> CResult<Self> {
        Ok(Self {
            cos: Tensor::from_vec(cos, (s, w), dev)?,
            sin: Tensor::from_vec(sin, (s, w), dev)?,
        })
    }

    /// Rotate adjacent channel pairs `(2k, 2k+1)` over the full width, in float32, before
    /// the head split (§2.7).
    ///
    /// # Shapes
    /// `xs [N, S, W]` → `[N, S, W]`.
    pub fn apply(&self, xs: &Tensor) -> CResult<Tensor> {
        let (n, s, w) = xs.dims3()?;
        let dt = xs.dtype();
        let x = xs.to_dtype(DType::F32)?.reshape((n, s, w / 2, 2))?;
        let re = x.narrow(3, 0, 1)?; // [N, S, W/2, 1]
        let im = x.narrow(3, 1, 1)?;
        let c = self.cos.reshape((1, s, w / 2, 2))?.narrow(3, 0, 1)?;
        let sn = self.sin.reshape((1, s, w / 2, 2))?.narrow(3, 0, 1)?;
        let o_re = (re.broadcast_mul(&c)? - im.broadcast_mul(&sn)?)?;
        let o_im = (im.broadcast_mul(&c)? + re.broadcast_mul(&sn)?)?;
        Tensor::cat(&[o_re, o_im], 3)?
            .reshape((n, s, w))?
            .to_dtype(dt)
    }
}

/// `Attention` with `to_q/k/v`, `to_out.0` and q/k RMSNorm across heads (weight, ε 1e-5).
#[derive(Debug, Clone)]
struct Attn {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    norm_q: Tensor,
    norm_k: Tensor,
    heads: usize,
}

impl Attn {
    fn new(vb: VarBuilder, q_dim: usize, kv_dim: usize, heads: usize) -> CResult<Self> {
        Ok(Self {
            to_q: Linear::new(vb.pp("to_q"), q_dim, q_dim, true)?,
            to_k: Linear::new(vb.pp("to_k"), kv_dim, q_dim, true)?,
            to_v: Linear::new(vb.pp("to_v"), kv_dim, q_dim, true)?,
            to_out: Linear::new(vb.pp("to_out.0"), q_dim, q_dim, true)?,
            norm_q: vb.get(q_dim, "norm_q.weight")?,
            norm_k: vb.get(q_dim, "norm_k.weight")?,
            heads,
        })
    }

    /// `RMSw(to_q(x))`.
    fn q(&self, xs: &Tensor) -> CResult<Tensor> {
        rms_norm(&self.to_q.forward(xs)?, Some(&self.norm_q), QK_EPS)
    }

    /// `(RMSw(to_k(c)), to_v(c))`.
    fn kv(&self, ctx: &Tensor) -> CResult<(Tensor, Tensor)> {
        let k = rms_norm(&self.to_k.forward(ctx)?, Some(&self.norm_k), QK_EPS)?;
        Ok((k, self.to_v.forward(ctx)?))
    }

    /// `to_out(sdpa(q, k, v))` with an optional additive bias over keys.
    ///
    /// # Shapes
    /// `q [N, Sq, W]`, `k, v [N, Sk, W]`, `bias [N, 1, 1, Sk]` → `[N, Sq, W]`.
    fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> CResult<Tensor> {
        let o = multi_head_attention(q, k, v, self.heads, bias)?;
        self.to_out.forward(&o)
    }
}

/// `FeedForward(dim, "gelu-approximate")`: `net.0.proj` → GELU(tanh) → `net.2`.
#[derive(Debug, Clone)]
struct Ff {
    proj: Linear,
    out: Linear,
}

impl Ff {
    fn new(vb: VarBuilder, dim: usize) -> CResult<Self> {
        Ok(Self {
            proj: Linear::new(vb.pp("net.0.proj"), dim, 4 * dim, true)?,
            out: Linear::new(vb.pp("net.2"), 4 * dim, dim, true)?,
        })
    }

    fn forward(&self, xs: &Tensor) -> CResult<Tensor> {
        self.out.forward(&gelu_tanh(&self.proj.forward(xs)?)?)
    }
}

/// `AdaLayerNormSingle(dim)`: `e = linear_2(SiLU(linear_1(feat256(t))))`,
/// `temb = linear(SiLU(e))`.
#[derive(Debug, Clone)]
struct AdaLnSingle {
    linear_1: Linear,
    linear_2: Linear,
    linear: Linear,
}

impl AdaLnSingle {
    fn new(vb: VarBuilder, dim: usize) -> CResult<Self> {
        let te = vb.pp("emb.timestep_embedder");
        Ok(Self {
            linear_1: Linear::new(te.pp("linear_1"), 256, dim, true)?,
            linear_2: Linear::new(te.pp("linear_2"), dim, dim, true)?,
            linear: Linear::new(vb.pp("linear"), dim, 6 * dim, true)?,
        })
    }

    /// Token-wise embedding of a flat list of timesteps; computed once per distinct value and
    /// gathered (the same numbers as per-token evaluation).
    ///
    /// # Shapes
    /// `ts [N]` → `(temb [N, 6·dim], e [N, dim])`.
    fn forward(&self, ts: &[f32], dtype: DType, dev: &Device) -> CResult<(Tensor, Tensor)> {
        let mut uniq: Vec<f32> = Vec::new();
        let idx: Vec<u32> = ts
            .iter()
            .map(
                |t| match uniq.iter().position(|u| u.to_bits() == t.to_bits()) {
                    Some(i) => i as u32,
                    None => {
                        uniq.push(*t);
                        (uniq.len() - 1) as u32
                    }
                },
            )
            .collect();
        let feat = Tensor::from_vec(tables::timestep_features(&uniq), (uniq.len(), 256), dev)?
            .to_dtype(dtype)?;
        let e = self
            .linear_2
            .forward(&candle_nn::ops::silu(&self.linear_1.forward(&feat)?)?)?;
        let temb = self.linear.forward(&candle_nn::ops::silu(&e)?)?;
        let idx = Tensor::from_vec(idx, ts.len(), dev)?;
        Ok((temb.index_select(&idx, 0)?, e.index_select(&idx, 0)?))
    }
}

/// Per-token modulation `table [6, D] + temb [N, S, 6, D]`, split into the six `[N, S, D]`
/// rows in the reference's order (shift, scale, gate) × 2.
fn modulation(table: &Tensor, temb: &Tensor) -> CResult<Vec<Tensor>> {
    let (n, s, six_d) = temb.dims3()?;
    let d = six_d / 6;
    let m = temb
        .reshape((n, s, 6, d))?
        .broadcast_add(&table.reshape((1, 1, 6, d))?)?;
    (0..6).map(|i| m.narrow(2, i, 1)?.squeeze(2)).collect()
}

/// `x·(1 + scale) + shift`.
fn modulate(xs: &Tensor, shift: &Tensor, scale: &Tensor) -> CResult<Tensor> {
    (xs * (scale + 1.0)?)? + shift
}

/// One LTX video block (§4.4).
#[derive(Debug, Clone)]
struct VideoBlock {
    table: Tensor,
    attn1: Attn,
    attn2: Attn,
    ff: Ff,
    eps: f64,
    cross_view: bool,
}

impl VideoBlock {
    fn new(vb: VarBuilder, cfg: &GeActDitConfig, index: usize) -> CResult<Self> {
        let d = cfg.dim();
        Ok(Self {
            table: vb.get((6, d), "scale_shift_table")?,
            attn1: Attn::new(vb.pp("attn1"), d, d, cfg.num_attention_heads)?,
            attn2: Attn::new(vb.pp("attn2"), d, d, cfg.num_attention_heads)?,
            ff: Ff::new(vb.pp("ff"), d)?,
            eps: cfg.norm_eps,
            cross_view: index.is_multiple_of(3),
        })
    }

    /// # Shapes
    /// `xs [(B V), S, D]`, `temb [(B V), S, 6D]`, `ctx [B, Lt, D]`, `text_bias [B, 1, 1, Lt]`
    /// → `[(B V), S, D]`.
    fn forward(
        &self,
        xs: &Tensor,
        temb: &Tensor,
        rope: &Rope,
        ctx: &Tensor,
        text_bias: &Tensor,
        n_view: usize,
    ) -> CResult<Tensor> {
        let (bv, s, d) = xs.dims3()?;
        let b = bv / n_view;
        let m = modulation(&self.table, temb)?;
        let a = modulate(&rms_norm(xs, None, self.eps)?, &m[0], &m[1])?;
        let q = rope.apply(&self.attn1.q(&a)?)?;
        let (k, v) = self.attn1.kv(&a)?;
        let k = rope.apply(&k)?;
        let o = if self.cross_view {
            let r = |t: &Tensor| t.reshape((b, n_view * s, d));
            let o = self.attn1.attend(&r(&q)?, &r(&k)?, &r(&v)?, None)?;
            o.reshape((bv, s, d))?
        } else {
            self.attn1.attend(&q, &k, &v, None)?
        };
        let xs = (xs + (&m[2] * o)?)?;
        // text cross-attention: raw residual stream, no norm, no modulation, no gate
        let xq = xs.reshape((b, n_view * s, d))?;
        let q = self.attn2.q(&xq)?;
        let (k, v) = self.attn2.kv(ctx)?;
        let o = self.attn2.attend(&q, &k, &v, Some(text_bias))?;
        let xs = (xs + o.reshape((bv, s, d))?)?;
        let f = self
            .ff
            .forward(&modulate(&rms_norm(&xs, None, self.eps)?, &m[3], &m[4])?)?;
        xs + (&m[5] * f)?
    }
}

/// One action block (§5.3); its cross-attention reads the same-layer video output.
#[derive(Debug, Clone)]
struct ActionBlock {
    table: Tensor,
    attn1: Attn,
    attn2: Attn,
    ff: Ff,
    eps: f64,
}

/// A layer's cross-attention keys and values over the video tokens, `[B, V·S, Da]` each.
#[derive(Debug, Clone)]
pub struct CrossKv {
    k: Tensor,
    v: Tensor,
}

impl ActionBlock {
    fn new(vb: VarBuilder, cfg: &GeActDitConfig) -> CResult<Self> {
        let da = cfg.action_dim_model();
        let heads = cfg.action_num_attention_heads.unwrap_or(1);
        Ok(Self {
            table: vb.get((6, da), "scale_shift_table")?,
            attn1: Attn::new(vb.pp("attn1"), da, da, heads)?,
            attn2: Attn::new(vb.pp("attn2"), da, cfg.dim(), heads)?,
            ff: Ff::new(vb.pp("ff"), da)?,
            eps: cfg.norm_eps,
        })
    }

    /// # Shapes
    /// `video [B, V·S, D]` → keys, values `[B, V·S, Da]`.
    fn cross_kv(&self, video: &Tensor) -> CResult<CrossKv> {
        let (k, v) = self.attn2.kv(video)?;
        Ok(CrossKv { k, v })
    }

    /// # Shapes
    /// `xs [B, Sa, Da]`, `temb [B, Sa, 6Da]` → `[B, Sa, Da]`.
    fn forward(&self, xs: &Tensor, temb: &Tensor, rope: &Rope, kv: &CrossKv) -> CResult<Tensor> {
        let m = modulation(&self.table, temb)?;
        let a = modulate(&rms_norm(xs, None, self.eps)?, &m[0], &m[1])?;
        let q = rope.apply(&self.attn1.q(&a)?)?;
        let (k, v) = self.attn1.kv(&a)?;
        let k = rope.apply(&k)?;
        let xs = (xs + (&m[2] * self.attn1.attend(&q, &k, &v, None)?)?)?;
        let q = self.attn2.q(&xs)?;
        let xs = (&xs + self.attn2.attend(&q, &kv.k, &kv.v, None)?)?;
        let f = self
            .ff
            .forward(&modulate(&rms_norm(&xs, None, self.eps)?, &m[3], &m[4])?)?;
        xs + (&m[5] * f)?
    }
}

/// The video stream before its blocks (shared by every block).
struct VideoPre {
    /// `[(B V), S, D]` input tokens.
    xs: Tensor,
    /// `[(B V), S, 6D]` per-token modulation.
    temb: Tensor,
    /// `[(B V), S, D]` the head's embedding.
    e: Tensor,
    /// `[B, Lt, D]` projected text.
    ctx: Tensor,
    /// `[B, 1, 1, Lt]` text padding bias.
    bias: Tensor,
    rope: Rope,
    n_view: usize,
}

impl VideoPre {
    fn block(&self, blk: &VideoBlock, xs: &Tensor) -> CResult<Tensor> {
        blk.forward(
            xs,
            &self.temb,
            &self.rope,
            &self.ctx,
            &self.bias,
            self.n_view,
        )
    }
}

/// The action stream before its blocks.
struct ActionPre {
    /// `[B, K + 1 + T, Da]` input tokens.
    hs: Tensor,
    /// `[B, Sa, 6Da]` per-token modulation.
    temb: Tensor,
    /// `[B, Sa, Da]` the head's embedding.
    e: Tensor,
    rope: Rope,
    /// Extra tokens K.
    k: usize,
    /// Tokens before the actions (K + state).
    skip: usize,
    /// Actions T.
    t: usize,
}

/// The video-side inputs of one forward.
#[derive(Debug, Clone)]
pub struct VideoInputs<'a> {
    /// `[(B V), S, C]` packed latents (token order (f, i, j), j fastest; rows b-major).
    pub latents: &'a Tensor,
    /// Per-token timestep, `(B V)·S` values (0 on memory frames, t on future frames).
    pub timestep: &'a [f32],
    /// `[B, Lt, Ct]` text states.
    pub text: &'a Tensor,
    /// `[B, Lt]` text mask (1 = real token), any dtype.
    pub text_mask: &'a Tensor,
    /// Views V.
    pub n_view: usize,
    /// Latent frames F.
    pub frames: usize,
    /// Latent grid height h.
    pub height: usize,
    /// Latent grid width w.
    pub width: usize,
}

/// The action-side inputs of one forward.
#[derive(Debug, Clone)]
pub struct ActionInputs<'a> {
    /// `[B, T, a]` noisy actions.
    pub actions: &'a Tensor,
    /// The action timestep of each sample (`B` values; every action token of a sample shares it).
    pub timestep: &'a [f32],
    /// `[B, 1, a]` history state token, or `None`.
    pub state: Option<&'a Tensor>,
    /// Extra tokens prepended after `action_proj_in`.
    pub extra: Option<ExtraTokens<'a>>,
}

/// Extra action-stream tokens (Robust-WAM's queries) in GE-Act's own terms.
#[derive(Debug, Clone, Copy)]
pub struct ExtraTokens<'a> {
    /// `[B or 1, K, Da]` token values.
    pub tokens: &'a Tensor,
    /// RoPE positions (the state holds 0, action step k holds k; `None` = identity). K values.
    pub positions: &'a [Option<f32>],
    /// Each sample's timestep for the extra tokens. B values.
    pub timesteps: &'a [f32],
}

/// What the video stream hands the action expert: per layer the cross-attention keys/values.
#[derive(Debug, Clone)]
pub struct VideoCache {
    /// One entry per layer.
    pub kv: Vec<CrossKv>,
}

/// The action expert's outputs.
#[derive(Debug, Clone)]
pub struct ActionOutput {
    /// `[B, T, a_out]` action velocity.
    pub pred: Tensor,
    /// `[B, K, Da]` last-block outputs at the extra tokens (raw residual stream).
    pub extra_hidden: Option<Tensor>,
}

/// The GE-Act DiT + action expert.
pub struct GeActDit {
    proj_in: Linear,
    table: Tensor,
    time_embed: AdaLnSingle,
    view_embed: Tensor,
    view_ada: Linear,
    caption_1: Linear,
    caption_2: Linear,
    blocks: Vec<VideoBlock>,
    proj_out: Linear,
    action_proj_in: Linear,
    action_table: Tensor,
    action_time_embed: AdaLnSingle,
    action_blocks: Vec<ActionBlock>,
    action_proj_out: Linear,
    cfg: GeActDitConfig,
    vars: VarMap,
    device: Device,
    dtype: DType,
}

impl std::fmt::Debug for GeActDit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GeActDit")
            .field("cfg", &self.cfg)
            .field("dtype", &self.dtype)
            .finish()
    }
}

impl GeActDit {
    /// Build from named tensors (the diffusers checkpoint keys). Strict: every missing,
    /// unexpected or mis-shaped tensor is reported by name. All tensors become trainable
    /// `Var`s in `dtype` on `device`.
    pub fn from_tensors(
        cfg: &GeActDitConfig,
        tensors: HashMap<String, Tensor>,
        source: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        cfg.validate()?;
        check_strict(&cfg.param_shapes(), &tensors, source)?;
        let vars = VarMap::new();
        {
            let mut data = vars.data().lock().expect("varmap lock");
            for (k, t) in tensors {
                let t = t.to_device(device)?.to_dtype(dtype)?;
                data.insert(k, Var::from_tensor(&t)?);
            }
        }
        let vb = VarBuilder::from_varmap(&vars, dtype, device);
        let d = cfg.dim();
        let da = cfg.action_dim_model();
        let blocks = (0..cfg.num_layers)
            .map(|i| VideoBlock::new(vb.pp(format!("transformer_blocks.{i}")), cfg, i))
            .collect::<CResult<Vec<_>>>()?;
        let action_blocks = (0..cfg.num_layers)
            .map(|i| ActionBlock::new(vb.pp(format!("action_blocks.{i}")), cfg))
            .collect::<CResult<Vec<_>>>()?;
        Ok(Self {
            proj_in: Linear::new(vb.pp("proj_in"), cfg.in_channels, d, true)?,
            table: vb.get((2, d), "scale_shift_table")?,
            time_embed: AdaLnSingle::new(vb.pp("time_embed"), d)?,
            view_embed: vb.get((cfg.max_view, d), "view_embed")?,
            view_ada: Linear::new(vb.pp("view_ada.1"), d, 6 * d, true)?,
            caption_1: Linear::new(
                vb.pp("caption_projection.linear_1"),
                cfg.caption_channels,
                d,
                true,
            )?,
            caption_2: Linear::new(vb.pp("caption_projection.linear_2"), d, d, true)?,
            blocks,
            proj_out: Linear::new(vb.pp("proj_out"), d, cfg.out_channels, true)?,
            action_proj_in: Linear::new(vb.pp("action_proj_in"), cfg.a_in(), da, true)?,
            action_table: vb.get((2, da), "action_scale_shift_table")?,
            action_time_embed: AdaLnSingle::new(vb.pp("action_time_embed"), da)?,
            action_blocks,
            action_proj_out: Linear::new(vb.pp("action_proj_out"), da, cfg.a_out(), true)?,
            cfg: cfg.clone(),
            vars,
            device: device.clone(),
            dtype,
        })
    }

    /// The config.
    pub fn config(&self) -> &GeActDitConfig {
        &self.cfg
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The weight / activation dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Every parameter with its checkpoint key, sorted by key.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        crate::wam::sorted_vars(&self.vars)
    }

    /// All parameters as plain tensors under the checkpoint keys.
    pub fn state_dict(&self) -> BTreeMap<String, Tensor> {
        self.named_vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect()
    }

    /// `caption_projection(text)`: Linear → GELU(tanh) → Linear.
    ///
    /// # Shapes
    /// `text [B, Lt, Ct]` → `[B, Lt, D]`.
    pub fn caption_projection(&self, text: &Tensor) -> CResult<Tensor> {
        self.caption_2
            .forward(&gelu_tanh(&self.caption_1.forward(text)?)?)
    }

    /// The video RoPE tables `[S, D]` for an `F × h × w` latent grid.
    pub fn video_rope(&self, frames: usize, height: usize, width: usize) -> CResult<Rope> {
        let d = self.cfg.dim();
        let (c, s) = tables::video_rope(frames, height, width, d);
        Rope::new(c, s, frames * height * width, d, &self.device)
    }

    /// The action RoPE tables `[Sa, Da]` at explicit positions.
    pub fn action_rope(&self, positions: &[Option<f32>]) -> CResult<Rope> {
        let da = self.cfg.action_dim_model();
        let (c, s) = tables::action_rope(positions, da);
        Rope::new(c, s, positions.len(), da, &self.device)
    }

    fn check_video(&self, v: &VideoInputs) -> Result<(usize, usize)> {
        let (bv, s, c) = v.latents.dims3()?;
        let want_s = v.frames * v.height * v.width;
        if v.n_view == 0 || v.n_view > self.cfg.max_view || bv % v.n_view != 0 {
            return Err(WamError::Input(format!(
                "{} views for {bv} video rows: need 1..={} views and rows = B × V",
                v.n_view, self.cfg.max_view
            )));
        }
        if s != want_s || c != self.cfg.in_channels {
            return Err(WamError::Input(format!(
                "video latents [{bv}, {s}, {c}] do not fit F·h·w = {}·{}·{} = {want_s} tokens × {} channels",
                v.frames, v.height, v.width, self.cfg.in_channels
            )));
        }
        if v.timestep.len() != bv * s {
            return Err(WamError::Input(format!(
                "{} video timesteps for {bv} × {s} tokens",
                v.timestep.len()
            )));
        }
        let b = bv / v.n_view;
        let (tb, _, ct) = v.text.dims3()?;
        if tb != b || ct != self.cfg.caption_channels || v.text_mask.dims() != [b, v.text.dim(1)?] {
            return Err(WamError::Input(format!(
                "text {:?} / mask {:?} do not fit batch {b} × Lt × {}",
                v.text.dims(),
                v.text_mask.dims(),
                self.cfg.caption_channels
            )));
        }
        Ok((b, s))
    }

    /// The video stream (§4): every block's output, and the video velocity when `head`.
    ///
    /// # Shapes
    /// → (`L` tensors `[(B V), S, D]`, `[(B V), S, C]`).
    pub fn video_forward(
        &self,
        v: &VideoInputs,
        head: bool,
    ) -> Result<(Vec<Tensor>, Option<Tensor>)> {
        let (b, s) = self.check_video(v)?;
        let pre = self.video_pre(v, b, s)?;
        let mut xs = pre.xs.clone();
        let mut outs = Vec::with_capacity(self.blocks.len());
        for blk in &self.blocks {
            xs = pre.block(blk, &xs)?;
            outs.push(xs.clone());
        }
        let pred = if head {
            let sh = self.table.narrow(0, 0, 1)?.broadcast_add(&pre.e)?;
            let sc = self.table.narrow(0, 1, 1)?.broadcast_add(&pre.e)?;
            let y = modulate(&layer_norm(&xs, None, None, 1e-6)?, &sh, &sc)?;
            Some(self.proj_out.forward(&y)?)
        } else {
            None
        };
        Ok((outs, pred))
    }

    /// Everything of the video stream before its blocks: the input tokens, the per-token
    /// modulation, the projected text with its bias, the RoPE tables.
    fn video_pre(&self, v: &VideoInputs, b: usize, s: usize) -> Result<VideoPre> {
        let dt = self.dtype;
        let d = self.cfg.dim();
        let bv = b * v.n_view;
        let xs = self.proj_in.forward(&v.latents.to_dtype(dt)?)?; // [(B V), S, D]
        let (temb, e) = self.time_embed.forward(v.timestep, dt, &self.device)?;
        let temb = temb.reshape((b, v.n_view, s, 6 * d))?;
        let e = e.reshape((b, v.n_view, s, d))?;
        let u = self.view_embed.narrow(0, 0, v.n_view)?; // [V, D]
        let vada = self.view_ada.forward(&candle_nn::ops::silu(&u)?)?; // [V, 6D]
        let temb = temb
            .broadcast_add(&vada.reshape((1, v.n_view, 1, 6 * d))?)?
            .reshape((bv, s, 6 * d))?;
        let e = e
            .broadcast_add(&u.reshape((1, v.n_view, 1, d))?)?
            .reshape((bv, s, d))?;
        let ctx = self.caption_projection(&v.text.to_dtype(dt)?)?;
        let bias =
            mask_to_bias(v.text_mask, TEXT_PAD_BIAS, dt)?.reshape((b, 1, 1, v.text.dim(1)?))?;
        let rope = self.video_rope(v.frames, v.height, v.width)?;
        Ok(VideoPre {
            xs,
            temb,
            e,
            ctx,
            bias,
            rope,
            n_view: v.n_view,
        })
    }

    /// Per-layer cross-attention keys/values of the action expert over video block outputs.
    ///
    /// # Shapes
    /// `outs`: `L` tensors `[(B V), S, D]` → `L` × `[B, V·S, Da]`.
    pub fn video_cache(&self, outs: &[Tensor], n_view: usize) -> Result<VideoCache> {
        if outs.len() != self.action_blocks.len() {
            return Err(WamError::Input(format!(
                "{} video layers for {} action blocks",
                outs.len(),
                self.action_blocks.len()
            )));
        }
        let kv = outs
            .iter()
            .zip(&self.action_blocks)
            .map(|(o, blk)| {
                let (bv, s, d) = o.dims3()?;
                blk.cross_kv(&o.reshape((bv / n_view, n_view * s, d))?)
            })
            .collect::<CResult<Vec<_>>>()?;
        Ok(VideoCache { kv })
    }

    /// The action expert (§5) against a video cache: `[extra ; state ; actions]` after
    /// `action_proj_in`, per-token time (extra tokens: their own; state 0; actions t), RoPE at
    /// the extra tokens' positions, then the state at 0 and action k at k (without a state:
    /// action k at k − 1); the head drops the extra tokens and the state.
    pub fn action_forward(&self, a: &ActionInputs, cache: &VideoCache) -> Result<ActionOutput> {
        let pre = self.action_pre(a)?;
        let b = a.actions.dim(0)?;
        if cache.kv.len() != self.action_blocks.len() {
            return Err(WamError::Input(
                "video cache has the wrong number of layers".into(),
            ));
        }
        let mut hs = pre.hs.clone();
        for (blk, kv) in self.action_blocks.iter().zip(&cache.kv) {
            if kv.k.dim(0)? != b {
                return Err(WamError::Input(format!(
                    "video cache batch {} for action batch {b}",
                    kv.k.dim(0)?
                )));
            }
            hs = blk.forward(&hs, &pre.temb, &pre.rope, kv)?;
        }
        self.action_finish(&pre, &hs)
    }

    /// Everything of the action stream before its blocks (tokens, per-token modulation, RoPE).
    fn action_pre(&self, a: &ActionInputs) -> Result<ActionPre> {
        let dt = self.dtype;
        let (b, t, ch) = a.actions.dims3()?;
        if ch != self.cfg.a_in() || a.timestep.len() != b {
            return Err(WamError::Input(format!(
                "actions {:?} with {} timesteps: need [B, T, {}] and B timesteps",
                a.actions.dims(),
                a.timestep.len(),
                self.cfg.a_in()
            )));
        }
        let mut toks = a.actions.to_dtype(dt)?;
        let mut positions: Vec<Option<f32>> = Vec::new();
        let n_state = if let Some(s) = a.state {
            if s.dims() != [b, 1, ch] {
                return Err(WamError::Input(format!(
                    "state {:?}: need [{b}, 1, {ch}]",
                    s.dims()
                )));
            }
            toks = Tensor::cat(&[&s.to_dtype(dt)?, &toks], 1)?;
            1
        } else {
            0
        };
        positions.extend((0..t + n_state).map(|p| Some(p as f32)));
        let mut hs = self.action_proj_in.forward(&toks)?; // [B, 1+T, Da]
        let da = self.cfg.action_dim_model();
        let mut k = 0;
        let mut times: Vec<f32> = Vec::new();
        if let Some(ExtraTokens {
            tokens: q,
            positions: qpos,
            timesteps: qt,
        }) = a.extra
        {
            let (qb, qk, qd) = q.dims3()?;
            if qd != da || (qb != 1 && qb != b) || qpos.len() != qk || qt.len() != b {
                return Err(WamError::Input(format!(
                    "extra tokens {:?} with {} positions / {} timesteps: need [1 or {b}, K, {da}]",
                    q.dims(),
                    qpos.len(),
                    qt.len()
                )));
            }
            k = qk;
            let q = q.to_dtype(dt)?.broadcast_as((b, qk, da))?;
            hs = Tensor::cat(&[&q, &hs], 1)?;
            let mut p = qpos.to_vec();
            p.extend(positions);
            positions = p;
            for &tb in qt {
                times.extend(std::iter::repeat_n(tb, qk));
            }
        }
        // per-token timesteps, row b: [extra (t_q) ; state (0) ; actions (t)]
        let sa = k + n_state + t;
        let mut tok_t = Vec::with_capacity(b * sa);
        for (bi, &tb) in a.timestep.iter().enumerate() {
            tok_t.extend_from_slice(&times[bi * k..bi * k + k]);
            tok_t.extend(std::iter::repeat_n(0.0f32, n_state));
            tok_t.extend(std::iter::repeat_n(tb, t));
        }
        let (temb, e) = self.action_time_embed.forward(&tok_t, dt, &self.device)?;
        let temb = temb.reshape((b, sa, 6 * da))?;
        let e = e.reshape((b, sa, da))?;
        let rope = self.action_rope(&positions)?;
        Ok(ActionPre {
            hs,
            temb,
            e,
            rope,
            k,
            skip: k + n_state,
            t,
        })
    }

    /// The action head on the last block's output: the extra tokens' states and the velocity.
    fn action_finish(&self, pre: &ActionPre, hs: &Tensor) -> Result<ActionOutput> {
        let (k, t) = (pre.k, pre.t);
        let extra_hidden = if k > 0 {
            Some(hs.narrow(1, 0, k)?)
        } else {
            None
        };
        let skip = pre.skip;
        let x = hs.narrow(1, skip, t)?;
        let e = pre.e.narrow(1, skip, t)?;
        let sh = self.action_table.narrow(0, 0, 1)?.broadcast_add(&e)?;
        let sc = self.action_table.narrow(0, 1, 1)?.broadcast_add(&e)?;
        let y = modulate(&layer_norm(&x, None, None, 1e-6)?, &sh, &sc)?;
        let pred = self.action_proj_out.forward(&y)?;
        Ok(ActionOutput { pred, extra_hidden })
    }

    /// The joint forward (§6) and its backward with gradient checkpointing (the reference
    /// trains with `gradient_checkpointing`): the forward keeps only every block's (detached)
    /// input on both streams; the backward recomputes one block at a time and back-propagates
    /// `⟨block output, upstream gradient⟩` — the action blocks last to first (each also hands a
    /// gradient to the video output it cross-attends to), then the video blocks last to first
    /// (upstream = the next block's input gradient + the action block's). The parts before the
    /// blocks (embeddings, time modulation, text projection, extra tokens) stay in the graph, so
    /// their gradients arrive through every segment that reads them. `loss_of` maps the action
    /// output to the scalar to minimise; gradients are summed for `vars`. Peak activation memory
    /// drops from every block's to one block's plus the boundaries, for one extra forward.
    ///
    /// Returns (the detached loss, the detached action output, the gradients).
    pub fn checkpointed_backward(
        &self,
        v: &VideoInputs,
        a: &ActionInputs,
        vars: &[Tensor],
        loss_of: &dyn Fn(&ActionOutput) -> Result<Tensor>,
    ) -> Result<(Tensor, ActionOutput, GradStore)> {
        let (b, s) = self.check_video(v)?;
        let vp = self.video_pre(v, b, s)?;
        let n = self.blocks.len();
        let kv_of = |blk: &ActionBlock, o: &Tensor| -> CResult<CrossKv> {
            let (bv, s, d) = o.dims3()?;
            blk.cross_kv(&o.reshape((bv / vp.n_view, vp.n_view * s, d))?)
        };
        // forward, keeping the detached boundaries: bv[i] is block i's input, bv[n] the last output
        let mut bvs = vec![vp.xs.clone()];
        for (i, blk) in self.blocks.iter().enumerate() {
            let x = if i == 0 {
                vp.xs.clone()
            } else {
                bvs[i].clone()
            };
            bvs.push(vp.block(blk, &x)?.detach());
        }
        let ap = self.action_pre(a)?;
        let mut bas = vec![ap.hs.clone()];
        for (i, blk) in self.action_blocks.iter().enumerate() {
            let kv = kv_of(blk, &bvs[i + 1])?;
            let x = if i == 0 {
                ap.hs.clone()
            } else {
                bas[i].clone()
            };
            bas.push(blk.forward(&x, &ap.temb, &ap.rope, &kv)?.detach());
        }
        // the head and the loss from the last action boundary
        let xa = Var::from_tensor(&bas[n])?;
        let out = self.action_finish(&ap, xa.as_tensor())?;
        let loss = loss_of(&out)?;
        let mut grads = loss.backward()?;
        let mut ga = grads.remove(xa.as_tensor());
        let mut gvo: Vec<Option<Tensor>> = vec![None; n];
        let add = |x: Option<Tensor>, y: Option<&Tensor>| -> CResult<Option<Tensor>> {
            Ok(match (x, y) {
                (Some(x), Some(y)) => Some((x + y)?),
                (None, Some(y)) => Some(y.clone()),
                (x, None) => x,
            })
        };
        let accumulate = |into: &mut GradStore, from: &GradStore| -> CResult<()> {
            for t in vars {
                if let Some(g) = from.get(t) {
                    let sum = match into.get(t) {
                        Some(g0) => (g0 + g)?,
                        None => g.clone(),
                    };
                    into.insert(t, sum);
                }
            }
            Ok(())
        };
        // the action blocks, last to first
        for i in (0..n).rev() {
            let Some(g_out) = ga.take() else { break };
            let blk = &self.action_blocks[i];
            let vin = Var::from_tensor(&bvs[i + 1])?;
            let kv = kv_of(blk, vin.as_tensor())?;
            let ain = (i > 0).then(|| Var::from_tensor(&bas[i])).transpose()?;
            let x = ain
                .as_ref()
                .map_or_else(|| ap.hs.clone(), |v| v.as_tensor().clone());
            let y = blk.forward(&x, &ap.temb, &ap.rope, &kv)?;
            let g = (y * g_out)?.sum_all()?.backward()?;
            accumulate(&mut grads, &g)?;
            gvo[i] = g.get(vin.as_tensor()).cloned();
            ga = ain.and_then(|v| g.get(v.as_tensor()).cloned());
        }
        // the video blocks, last to first
        let mut gv: Option<Tensor> = None;
        for i in (0..n).rev() {
            let Some(g_out) = add(gv.take(), gvo[i].as_ref())? else {
                continue;
            };
            let vin = (i > 0).then(|| Var::from_tensor(&bvs[i])).transpose()?;
            let x = vin
                .as_ref()
                .map_or_else(|| vp.xs.clone(), |v| v.as_tensor().clone());
            let y = vp.block(&self.blocks[i], &x)?;
            let g = (y * g_out)?.sum_all()?.backward()?;
            accumulate(&mut grads, &g)?;
            gv = vin.and_then(|v| g.get(v.as_tensor()).cloned());
        }
        let out = ActionOutput {
            pred: out.pred.detach(),
            extra_hidden: out.extra_hidden.map(|h| h.detach()),
        };
        Ok((loss.detach(), out, grads))
    }

    /// The joint forward (§6): video blocks, their cache, the action expert.
    ///
    /// # Shapes
    /// → (`[(B V), S, C]` video velocity when `video_head`, the action output).
    pub fn forward(
        &self,
        v: &VideoInputs,
        a: &ActionInputs,
        video_head: bool,
    ) -> Result<(Option<Tensor>, ActionOutput)> {
        let (outs, pred_video) = self.video_forward(v, video_head)?;
        let cache = self.video_cache(&outs, v.n_view)?;
        Ok((pred_video, self.action_forward(a, &cache)?))
    }
}
