//! FastWAM (github.com/yuantianyuan01/FastWAM @ 45d8e14): a Wan2.2 TI2V-5B video DiT and a
//! 1 B action expert joined by Mixture-of-Transformers attention, trained with flow matching on
//! video latents and action chunks. Spec: `shared/fastwam/ARCHITECTURE.md`.
//!
//! One file per part, each readable beside the checkpoint key list:
//! [`config`] (YAML/JSON config, key → shape list), [`block`] (the shared `DiTBlock`),
//! [`video_dit`] (`mot.mixtures.video.*`), [`action_dit`] (`mot.mixtures.action.*`),
//! [`mot`] (joint layer and mask), [`checkpoint`] (`.pt` payload / safetensors, strict).
//! This file holds the model: joint forward, training loss (§7–§8) and the cached sampler (§9).

pub mod action_dit;
pub mod block;
pub mod checkpoint;
pub mod checkpointing;
pub mod config;
pub mod data;
pub mod fixture;
pub mod mot;
pub mod policy;
pub mod robust_fixture;
pub mod stats;
pub mod train;
pub mod vae;
pub mod vae_diffusers;
pub mod video_dit;

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::Rng;

use self::action_dit::ActionDit;
use self::config::FastWamConfig;
use self::mot::JointMask;
use self::video_dit::VideoDit;
use crate::nn::{mask_to_additive, Linear};
use crate::wam::flow_matching::FlowSchedule;
use crate::wam::{ExtraActionTokens, Result, StreamLoss, TrainOutput, WamError, WorldActionModel};

/// Named tensors recorded during a forward (fixture names such as `intermediate.layer0.q_cat`).
pub type Trace = BTreeMap<String, Tensor>;

/// Inputs of one joint forward (`FastWAM._predict_joint_noise` after `_append_proprio_to_context`).
#[derive(Debug, Clone)]
pub struct MotInputs {
    /// `[B, C, F, H, W]` noisy video latents (frame 0 = clean conditioning frame).
    pub latents_video: Tensor,
    /// B video timesteps `t = 1000σ`.
    pub timestep_video: Vec<f32>,
    /// `[B, T, a]` noisy actions.
    pub latents_action: Tensor,
    /// B action timesteps.
    pub timestep_action: Vec<f32>,
    /// `[B, L, Dt]` text states.
    pub context: Tensor,
    /// `[B, L]` uint8, 1 = valid token.
    pub context_mask: Tensor,
    /// `[B, P]` current proprio.
    pub proprio: Tensor,
}

/// Outputs of one joint forward.
#[derive(Debug, Clone)]
pub struct MotOutput {
    /// `[B, C, F, H, W]` predicted video velocity (all frames).
    pub pred_video: Tensor,
    /// `[B, T, a]` predicted action velocity.
    pub pred_action: Tensor,
    /// `[B, K, Da]` last-block outputs at the extra tokens.
    pub extra_hidden: Option<Tensor>,
}

/// A training batch (`FastWAM.training_loss` sample, after the VAE).
#[derive(Debug, Clone)]
pub struct FastWamBatch {
    /// `[B, C, F, H, W]` clean normalized latents.
    pub clean_latents: Tensor,
    /// `[B, T, a]` clean normalized actions.
    pub action: Tensor,
    /// `[B, L, Dt]` text states.
    pub context: Tensor,
    /// `[B, L]` uint8 (the dataset passes all ones).
    pub context_mask: Tensor,
    /// `[B, T, P]` (row 0 is used) or `[B, P]`.
    pub proprio: Tensor,
    /// `[B, 4(F−1)+1]` uint8 pixel-frame pad flags, or None.
    pub image_is_pad: Option<Tensor>,
    /// `[B, T]` uint8 action pad flags, or None.
    pub action_is_pad: Option<Tensor>,
}

/// The random draws of one training step (in the reference's call order: video noise, video u,
/// action noise, action u).
#[derive(Debug, Clone)]
pub struct FlowDraws {
    /// `[B, C, F, H, W]` ε.
    pub noise_video: Tensor,
    /// B uniforms for the video time.
    pub u_video: Vec<f32>,
    /// `[B, T, a]` ε′.
    pub noise_action: Tensor,
    /// B uniforms for the action time.
    pub u_action: Vec<f32>,
}

/// The streams and masks entering the joint layers.
struct Prepared {
    vs: video_dit::VideoStream,
    st_a: video_dit::StreamState,
    mask: Option<Tensor>,
    cm: Option<Tensor>,
    k: usize,
}

/// Loss targets of one training step.
#[derive(Debug, Clone)]
struct LossTargets {
    /// `[B, C, F, H, W]` ε − x0.
    target_v: Tensor,
    /// `[B, T, a]` ε′ − a0.
    target_a: Tensor,
    image_is_pad: Option<Tensor>,
    action_is_pad: Option<Tensor>,
}

/// The training loss with its parts.
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// Scalar `λ_v·L_video + λ_a·L_action`.
    pub loss_total: Tensor,
    /// Scalar `λ_v·L_video`.
    pub loss_video: Tensor,
    /// Scalar `λ_a·L_action`.
    pub loss_action: Tensor,
    /// Forward outputs.
    pub forward: MotOutput,
    /// B video timesteps used.
    pub timestep_video: Vec<f32>,
    /// B action timesteps used.
    pub timestep_action: Vec<f32>,
}

/// What action sampling conditions on (`infer_action`).
#[derive(Debug, Clone)]
pub struct FastWamObservation {
    /// `[B, C, 1, H, W]` normalized latent of the current image.
    pub first_frame_latents: Tensor,
    /// `[B, L, Dt]` text states.
    pub context: Tensor,
    /// `[B, L]` uint8.
    pub context_mask: Tensor,
    /// `[B, P]` current proprio.
    pub proprio: Tensor,
}

/// Per-layer cached video keys/values `[B, tpf, A]` (after RMSNorm + RoPE).
pub type VideoKvCache = Vec<(Tensor, Tensor)>;

/// What stays fixed across the sampler's steps on the action side: the embedded context
/// `[B, L', Da]` and each action block's cross-attention keys/values `[B, L', A]`.
#[derive(Debug, Clone)]
pub struct ActionContextCache {
    /// `[B, L', Da]` `text_embedding(context)` of the action expert.
    pub ctx: Tensor,
    /// Per layer `(norm_k(k(ctx)), v(ctx))`.
    pub cross_kv: Vec<(Tensor, Tensor)>,
}

/// The sampler's result with its per-step record.
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// `[B, T, a]` final actions (normalized action space).
    pub action: Tensor,
    /// Timesteps fed to the action expert.
    pub timesteps: Vec<f32>,
    /// Euler deltas σ_{i+1} − σ_i.
    pub deltas: Vec<f32>,
    /// N × `[B, T, a]` latents entering each step.
    pub latents_in: Vec<Tensor>,
    /// N × `[B, T, a]` predicted velocities.
    pub preds: Vec<Tensor>,
    /// The video KV cache.
    pub cache: VideoKvCache,
}

/// FastWAM: video expert + action expert + proprio encoder.
pub struct FastWam {
    /// The video expert.
    pub video: VideoDit,
    /// The action expert.
    pub action: ActionDit,
    proprio_encoder: Linear,
    cfg: FastWamConfig,
    vars: VarMap,
    video_schedule: FlowSchedule,
    action_schedule: FlowSchedule,
    device: Device,
    dtype: DType,
}

impl FastWam {
    /// Build from named tensors (checkpoint keys `mot.mixtures.*`, `proprio_encoder.*`).
    /// Strict: every missing, unexpected or mis-shaped tensor is reported by name. All tensors
    /// become trainable `Var`s in `dtype` on `device`.
    pub fn from_tensors(
        cfg: &FastWamConfig,
        tensors: HashMap<String, Tensor>,
        source: &str,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        cfg.validate()?;
        checkpoint::check_strict(&cfg.param_shapes(), &tensors, source)?;
        let vars = VarMap::new();
        {
            let mut data = vars.data().lock().expect("varmap lock");
            for (k, t) in tensors {
                let t = t.to_device(device)?.to_dtype(dtype)?;
                data.insert(k, Var::from_tensor(&t)?);
            }
        }
        let vb = VarBuilder::from_varmap(&vars, dtype, device);
        let video = VideoDit::new(vb.pp("mot.mixtures.video"), &cfg.video_dit_config)?;
        let action = ActionDit::new(vb.pp("mot.mixtures.action"), &cfg.action_dit_config)?;
        let proprio_encoder = Linear::new(
            vb.pp("proprio_encoder"),
            cfg.proprio_dim,
            cfg.video_dit_config.text_dim,
            true,
        )?;
        let s = &cfg.schedulers_and_loss;
        Ok(Self {
            video,
            action,
            proprio_encoder,
            cfg: cfg.clone(),
            vars,
            video_schedule: FlowSchedule::new(s.video_train_shift, s.video_num_train_timesteps),
            action_schedule: FlowSchedule::new(s.action_train_shift, s.action_num_train_timesteps),
            device: device.clone(),
            dtype,
        })
    }

    /// Load from a checkpoint file: the reference's `.pt` payload (`mot`, `proprio_encoder`,
    /// `step`, `torch_dtype`) or a safetensors file with the same keys (`mot.` prefixed).
    pub fn load(
        cfg: &FastWamConfig,
        path: &std::path::Path,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let ck = checkpoint::read_checkpoint(path)?;
        Self::from_tensors(cfg, ck.tensors, &path.display().to_string(), device, dtype)
    }

    /// Random init (for synthetic configs and tests): modulation ~ N(0,1)/sqrt(D), matrices
    /// ~ N(0,1)/sqrt(fan_in), 1-D weights 1 + 0.2N, biases 0.05N, from a seeded RNG.
    pub fn random(cfg: &FastWamConfig, seed: u64, device: &Device, dtype: DType) -> Result<Self> {
        let tensors = crate::wam::random_params(
            &cfg.param_shapes(),
            seed,
            device,
            |k| k.ends_with("modulation"),
            |_| false,
        )?;
        Self::from_tensors(cfg, tensors, "<random init>", device, dtype)
    }

    /// The config.
    pub fn config(&self) -> &FastWamConfig {
        &self.cfg
    }

    /// True when either expert's config asks for gradient checkpointing.
    pub fn gradient_checkpointing(&self) -> bool {
        self.cfg.video_dit_config.use_gradient_checkpointing
            || self.cfg.action_dit_config.use_gradient_checkpointing
    }

    /// The device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The activation / weight dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Every parameter with its checkpoint key, sorted by key.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        crate::wam::sorted_vars(&self.vars)
    }

    /// All parameters as plain tensors under the reference's keys (for saving).
    pub fn state_dict(&self) -> BTreeMap<String, Tensor> {
        self.named_vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect()
    }

    /// `_append_proprio_to_context`: `proprio_encoder(proprio)` appended after the L text tokens,
    /// its mask entry True.
    ///
    /// # Shapes
    /// `context [B, L, Dt]`, `mask [B, L]` u8, `proprio [B, P]` → `([B, L+1, Dt], [B, L+1] u8)`.
    pub fn append_proprio(
        &self,
        context: &Tensor,
        mask: &Tensor,
        proprio: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let tok = self
            .proprio_encoder
            .forward(&proprio.to_dtype(self.dtype)?)?
            .unsqueeze(1)?; // [B, 1, Dt]
        let ctx = Tensor::cat(&[&context.to_dtype(self.dtype)?, &tok], 1)?;
        let b = mask.dim(0)?;
        let ones = Tensor::ones((b, 1), DType::U8, mask.device())?;
        let m = Tensor::cat(&[&mask.to_dtype(DType::U8)?, &ones], 1)?;
        Ok((ctx, m))
    }

    fn ctx_additive(&self, mask: &Tensor) -> Result<Option<Tensor>> {
        let (b, l) = mask.dims2()?;
        let v = mask.to_dtype(DType::U8)?.flatten_all()?.to_vec1::<u8>()?;
        if v.iter().all(|&x| x != 0) {
            return Ok(None);
        }
        Ok(Some(
            mask_to_additive(mask, self.dtype)?.reshape((b, 1, 1, l))?,
        ))
    }

    /// Everything before the joint layers: proprio token, both `pre_dit`s, the joint mask, the
    /// context mask (and the pre-layer trace entries).
    fn prepare(
        &self,
        inp: &MotInputs,
        extra: Option<&ExtraActionTokens>,
        trace: Option<&mut Trace>,
    ) -> Result<Prepared> {
        let b = inp.latents_video.dim(0)?;
        if let Some(e) = extra {
            e.validate(self.cfg.action_dit_config.hidden_dim, b)?;
        }
        let (ctx, cmask) = self.append_proprio(&inp.context, &inp.context_mask, &inp.proprio)?;
        let lv = inp.latents_video.to_dtype(self.dtype)?;
        let la = inp.latents_action.to_dtype(self.dtype)?;
        let vs = self.video.pre_dit(&lv, &inp.timestep_video, &ctx)?;
        let st_a = self
            .action
            .pre_dit(&la, &inp.timestep_action, &ctx, extra)?;
        let (f, h, w) = vs.grid;
        let (sv, sa) = (f * h * w, st_a.xs.dim(1)?);
        let jm = JointMask::fastwam(
            sv,
            h * w,
            sa,
            self.cfg.video_dit_config.video_attention_mask_mode,
            self.cfg.action_sees_video,
        );
        let mask = if jm.all_allowed() {
            None
        } else {
            Some(jm.additive(self.dtype, &self.device)?)
        };
        let cm = self.ctx_additive(&cmask)?;
        if let Some(t) = trace {
            t.insert("intermediate.context_with_proprio".into(), ctx.clone());
            t.insert(
                "intermediate.context_mask_with_proprio".into(),
                cmask.clone(),
            );
            t.insert(
                "intermediate.video.freqs".into(),
                rope_as_complex(&vs.state.rope)?,
            );
            t.insert(
                "intermediate.action.freqs".into(),
                rope_as_complex(&st_a.rope)?,
            );
            t.insert(
                "intermediate.video.t".into(),
                expand_groups(&vs.t)?.squeeze(2)?,
            );
            t.insert(
                "intermediate.video.t_mod".into(),
                expand_groups(&vs.state.t_mod)?,
            );
            t.insert(
                "intermediate.action.t_mod".into(),
                st_a.t_mod.groups()[0].1.clone(),
            );
            t.insert("intermediate.video.tokens_in".into(), vs.state.xs.clone());
            t.insert("intermediate.video.context".into(), vs.state.ctx.clone());
            t.insert("intermediate.action.tokens_in".into(), st_a.xs.clone());
            t.insert("intermediate.action.context".into(), st_a.ctx.clone());
            t.insert(
                "intermediate.joint_attention_mask".into(),
                jm.to_tensor(&self.device)?,
            );
        }
        Ok(Prepared {
            vs,
            st_a,
            mask,
            cm,
            k: extra.map(|e| e.len()).unwrap_or(0),
        })
    }

    /// Heads after the last joint layer: video head + unpatchify, action head on the T action
    /// outputs, the extra tokens' hidden states split off.
    fn finish(
        &self,
        vs: &video_dit::VideoStream,
        st_a: &video_dit::StreamState,
        k: usize,
    ) -> Result<MotOutput> {
        let sa = st_a.xs.dim(1)?;
        let pred_video = self.video.post_dit(&vs.state.xs, &vs.t, vs.grid)?;
        let extra_hidden = if k > 0 {
            Some(st_a.xs.narrow(1, 0, k)?)
        } else {
            None
        };
        let pred_action = self.action.post_dit(&st_a.xs.narrow(1, k, sa - k)?)?;
        Ok(MotOutput {
            pred_video,
            pred_action,
            extra_hidden,
        })
    }

    /// One joint forward of both experts (`_predict_joint_noise`), optionally with extra
    /// action-stream tokens and a trace of the fixture's intermediates.
    ///
    /// # Shapes
    /// see [`MotInputs`] → [`MotOutput`]: `pred_video [B, C, F, H, W]`, `pred_action [B, T, a]`,
    /// `extra_hidden [B, K, Da]`.
    pub fn forward(
        &self,
        inp: &MotInputs,
        extra: Option<&ExtraActionTokens>,
        mut trace: Option<&mut Trace>,
    ) -> Result<MotOutput> {
        let Prepared {
            mut vs,
            mut st_a,
            mask,
            cm,
            k,
        } = self.prepare(inp, extra, trace.as_deref_mut())?;
        let nh = self.cfg.video_dit_config.num_heads;
        for (i, (vb, ab)) in self
            .video
            .blocks
            .iter()
            .zip(&self.action.blocks)
            .enumerate()
        {
            let tr = mot::joint_layer(
                vb,
                ab,
                &mut vs.state,
                &mut st_a,
                mask.as_ref(),
                cm.as_ref(),
                nh,
                trace.is_some(),
            )?;
            if let (Some(t), Some(tr)) = (trace.as_deref_mut(), tr) {
                if i == 0 {
                    t.insert("intermediate.layer0.q_cat".into(), tr.q_cat);
                    t.insert("intermediate.layer0.k_cat".into(), tr.k_cat);
                    t.insert("intermediate.layer0.v_cat".into(), tr.v_cat);
                }
                t.insert(format!("intermediate.layer{i}.mixed_attn"), tr.mixed_attn);
                t.insert(
                    format!("intermediate.layer{i}.video_out"),
                    vs.state.xs.clone(),
                );
                t.insert(format!("intermediate.layer{i}.action_out"), st_a.xs.clone());
            }
        }
        self.finish(&vs, &st_a, k)
    }

    /// `FastWAM.training_loss` (§8) with explicit draws: noising with the shifted σ, clean first
    /// latent frame, velocity MSE on video frames 1..F−1 and on the actions, padding masks, the
    /// bell-shaped per-sample weight, λ weights.
    pub fn training_loss(
        &self,
        batch: &FastWamBatch,
        draws: &FlowDraws,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<LossOutput> {
        let (inp, tg) = self.prepare_training(batch, draws)?;
        let out = self.forward(&inp, extra, None)?;
        let (loss_video, loss_action) = self.stream_losses(&out, &inp, &tg)?;
        let loss_total = (&loss_video + &loss_action)?;
        Ok(LossOutput {
            loss_total,
            loss_video,
            loss_action,
            forward: out,
            timestep_video: inp.timestep_video,
            timestep_action: inp.timestep_action,
        })
    }

    /// Noising (§7–§8): the forward inputs (noisy latents with a clean frame 0, noisy actions,
    /// timesteps, proprio row 0) and the loss targets.
    fn prepare_training(
        &self,
        batch: &FastWamBatch,
        draws: &FlowDraws,
    ) -> Result<(MotInputs, LossTargets)> {
        let dt = self.dtype;
        let x0 = batch.clean_latents.to_dtype(dt)?;
        let a0 = batch.action.to_dtype(dt)?;
        let (b, _c, f, _h, _w) = x0.dims5()?;
        if f < 2 {
            return Err(WamError::Input(format!(
                "training needs ≥ 2 latent frames, got {f}"
            )));
        }
        if draws.u_video.len() != b || draws.u_action.len() != b {
            return Err(WamError::Input(format!("need {b} u values per stream")));
        }
        let round = |t: f32| -> f32 {
            if dt == DType::BF16 {
                half::bf16::from_f32(t).to_f32()
            } else if dt == DType::F16 {
                half::f16::from_f32(t).to_f32()
            } else {
                t
            }
        };
        let tv: Vec<f32> = draws
            .u_video
            .iter()
            .map(|&u| round(self.video_schedule.training_t(u)))
            .collect();
        let ta: Vec<f32> = draws
            .u_action
            .iter()
            .map(|&u| round(self.action_schedule.training_t(u)))
            .collect();
        let sig = |ts: &[f32], s: &FlowSchedule, shape: &[usize]| -> Result<Tensor> {
            let v: Vec<f32> = ts.iter().map(|&t| s.sigma(t)).collect();
            Ok(Tensor::from_vec(v, shape.to_vec(), &self.device)?.to_dtype(dt)?)
        };
        let sv = sig(&tv, &self.video_schedule, &[b, 1, 1, 1, 1])?;
        let sa = sig(&ta, &self.action_schedule, &[b, 1, 1])?;
        let ev = draws.noise_video.to_dtype(dt)?;
        let ea = draws.noise_action.to_dtype(dt)?;
        let xt = (x0.broadcast_mul(&(sv.ones_like()? - &sv)?)? + ev.broadcast_mul(&sv)?)?;
        let xt = Tensor::cat(&[&x0.narrow(2, 0, 1)?, &xt.narrow(2, 1, f - 1)?], 2)?;
        let at = (a0.broadcast_mul(&(sa.ones_like()? - &sa)?)? + ea.broadcast_mul(&sa)?)?;
        let target_v = (&ev - &x0)?;
        let target_a = (&ea - &a0)?;
        let proprio = match batch.proprio.rank() {
            3 => batch.proprio.narrow(1, 0, 1)?.squeeze(1)?,
            _ => batch.proprio.clone(),
        };
        let inp = MotInputs {
            latents_video: xt,
            timestep_video: tv.clone(),
            latents_action: at,
            timestep_action: ta.clone(),
            context: batch.context.clone(),
            context_mask: batch.context_mask.clone(),
            proprio,
        };
        Ok((
            inp,
            LossTargets {
                target_v,
                target_a,
                image_is_pad: batch.image_is_pad.clone(),
                action_is_pad: batch.action_is_pad.clone(),
            },
        ))
    }

    /// `(λ_v·L_video, λ_a·L_action)` from the predictions (§8).
    fn stream_losses(
        &self,
        out: &MotOutput,
        inp: &MotInputs,
        tg: &LossTargets,
    ) -> Result<(Tensor, Tensor)> {
        let (b, _c, f, _h, _w) = tg.target_v.dims5()?;
        let (_, t_len, _) = tg.target_a.dims3()?;
        let (target_v, target_a) = (&tg.target_v, &tg.target_a);
        let (tv, ta) = (&inp.timestep_video, &inp.timestep_action);
        // video: per-frame MSE over frames 1..F-1, masked mean over valid frames
        let dv = (out.pred_video.narrow(2, 1, f - 1)? - target_v.narrow(2, 1, f - 1)?)?
            .to_dtype(DType::F32)?
            .sqr()?;
        let e = dv
            .mean_keepdim(4)?
            .mean_keepdim(3)?
            .mean_keepdim(1)?
            .reshape((b, f - 1))?; // [B, F-1]
        let tdf = self.cfg.temporal_downsample_factor;
        let vvalid: Vec<f32> = match &tg.image_is_pad {
            Some(p) => {
                let p = p.to_dtype(DType::U8)?.to_vec2::<u8>()?;
                let mut v = Vec::with_capacity(b * (f - 1));
                for row in &p {
                    for fi in 1..f {
                        let idx = (tdf * (fi - 1) + 1)..=(tdf * fi);
                        let pad = idx.clone().all(|i| row.get(i).copied().unwrap_or(1) != 0);
                        v.push(if pad { 0.0 } else { 1.0 });
                    }
                }
                v
            }
            None => vec![1.0; b * (f - 1)],
        };
        let lv = masked_mean(&e, &vvalid, b, f - 1, &self.device)?; // [B]
        let da = (out.pred_action.to_dtype(DType::F32)? - target_a.to_dtype(DType::F32)?)?.sqr()?;
        let ea_ = da.mean_keepdim(2)?.reshape((b, t_len))?; // [B, T]
        let avalid: Vec<f32> = match &tg.action_is_pad {
            Some(p) => p
                .to_dtype(DType::U8)?
                .flatten_all()?
                .to_vec1::<u8>()?
                .iter()
                .map(|&x| if x != 0 { 0.0 } else { 1.0 })
                .collect(),
            None => vec![1.0; b * t_len],
        };
        let la = masked_mean(&ea_, &avalid, b, t_len, &self.device)?;
        let wv: Vec<f32> = tv
            .iter()
            .map(|&t| self.video_schedule.training_weight(t))
            .collect();
        let wa: Vec<f32> = ta
            .iter()
            .map(|&t| self.action_schedule.training_weight(t))
            .collect();
        let wv = Tensor::from_vec(wv, b, &self.device)?;
        let wa = Tensor::from_vec(wa, b, &self.device)?;
        let s = &self.cfg.schedulers_and_loss;
        let loss_video = ((lv * wv)?.mean_all()? * s.loss_lambda_video as f64)?;
        let loss_action = ((la * wa)?.mean_all()? * s.loss_lambda_action as f64)?;
        Ok((loss_video, loss_action))
    }

    /// `prefill_video_cache`: the video expert alone over the first frame at timestep 0; per layer
    /// the keys/values after RMSNorm + RoPE.
    ///
    /// # Shapes
    /// `first_frame [B, C, 1, H, W]`, `ctx [B, L', Dt]` → per layer `([B, tpf, A], [B, tpf, A])`.
    pub fn prefill_video_cache(
        &self,
        first_frame: &Tensor,
        ctx: &Tensor,
        ctx_mask: Option<&Tensor>,
    ) -> Result<VideoKvCache> {
        let b = first_frame.dim(0)?;
        let mut vs = self
            .video
            .pre_dit(&first_frame.to_dtype(self.dtype)?, &vec![0.0; b], ctx)?;
        let nh = self.cfg.video_dit_config.num_heads;
        let mut cache = Vec::with_capacity(self.video.blocks.len());
        for vb in &self.video.blocks {
            cache.push(mot::video_only_layer(
                vb,
                &mut vs.state,
                None,
                ctx_mask,
                nh,
            )?);
        }
        Ok(cache)
    }

    /// Embed the context for the action expert and precompute every block's cross-attention
    /// keys/values (exact: they depend only on the context).
    ///
    /// # Shapes
    /// `ctx [B, L', Dt]` (with the proprio token) → [`ActionContextCache`].
    pub fn action_context_cache(&self, ctx: &Tensor) -> Result<ActionContextCache> {
        let emb = self.action.embed_context(ctx)?;
        let cross_kv = self
            .action
            .blocks
            .iter()
            .map(|b| b.cross_kv(&emb))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(ActionContextCache { ctx: emb, cross_kv })
    }

    /// One action-expert velocity with the video cache.
    ///
    /// # Shapes
    /// `x [B, T, a]`, `ctx [B, L', Dt]` (with the proprio token) → `([B, T, a], extra hidden
    /// [B, K, Da])`.
    pub fn action_velocity_cached(
        &self,
        x: &Tensor,
        t: f32,
        ctx: &Tensor,
        ctx_mask: Option<&Tensor>,
        cache: &VideoKvCache,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let cc = self.action_context_cache(ctx)?;
        self.action_velocity_with_caches(x, t, &cc, ctx_mask, cache, extra)
    }

    /// [`Self::action_velocity_cached`] with the action-side context cache precomputed.
    pub fn action_velocity_with_caches(
        &self,
        x: &Tensor,
        t: f32,
        cc: &ActionContextCache,
        ctx_mask: Option<&Tensor>,
        cache: &VideoKvCache,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let b = x.dim(0)?;
        let x = x.to_dtype(self.dtype)?;
        let mut st = self
            .action
            .pre_dit_embedded(&x, &vec![t; b], cc.ctx.clone(), extra)?;
        let nh = self.cfg.video_dit_config.num_heads;
        // action rows of the joint mask with F = 1: every frame-0 video token and every action token
        for ((ab, (k, v)), kv) in self.action.blocks.iter().zip(cache).zip(&cc.cross_kv) {
            mot::action_cached_layer(ab, &mut st, k, v, kv, None, ctx_mask, nh)?;
        }
        let k = extra.map(|e| e.len()).unwrap_or(0);
        let sa = st.xs.dim(1)?;
        let hidden = if k > 0 {
            Some(st.xs.narrow(1, 0, k)?)
        } else {
            None
        };
        Ok((self.action.post_dit(&st.xs.narrow(1, k, sa - k)?)?, hidden))
    }

    /// `infer_action`: encode the context with the proprio token, prefill the video cache on the
    /// first frame, then `steps` Euler steps of the action expert from `noise` with the inference
    /// shift (`x ← x + v̂·Δ_i`). No classifier-free guidance.
    ///
    /// # Shapes
    /// `noise [B, T, a]` → `action [B, T, a]`.
    pub fn infer_action(
        &self,
        obs: &FastWamObservation,
        noise: &Tensor,
        steps: usize,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<SampleOutput> {
        if self.cfg.video_dit_config.video_attention_mask_mode
            != config::VideoMaskMode::FirstFrameCausal
        {
            return Err(WamError::Config(
                "infer_action requires video_attention_mask_mode: first_frame_causal".into(),
            ));
        }
        let proprio = if obs.proprio.rank() == 1 {
            obs.proprio.unsqueeze(0)?
        } else {
            obs.proprio.clone()
        };
        let (ctx, cmask) = self.append_proprio(&obs.context, &obs.context_mask, &proprio)?;
        let cm = self.ctx_additive(&cmask)?;
        let cache = self.prefill_video_cache(&obs.first_frame_latents, &ctx, cm.as_ref())?;
        let cc = self.action_context_cache(&ctx)?;
        let sched = FlowSchedule::new(
            self.cfg.schedulers_and_loss.action_infer_shift,
            self.cfg.schedulers_and_loss.action_num_train_timesteps,
        );
        let (ts, ds) = sched.inference_schedule(steps);
        let mut x = noise.to_dtype(self.dtype)?;
        let (mut lat, mut preds) = (vec![], vec![]);
        for (t, d) in ts.iter().zip(&ds) {
            let (v, _) =
                self.action_velocity_with_caches(&x, *t, &cc, cm.as_ref(), &cache, extra)?;
            lat.push(x.clone());
            preds.push(v.clone());
            x = (x + (v * *d as f64)?)?;
        }
        Ok(SampleOutput {
            action: x.to_dtype(DType::F32)?,
            timesteps: ts,
            deltas: ds,
            latents_in: lat,
            preds,
            cache,
        })
    }
}

/// RoPE factors as the fixture stores them (`view_as_real`): `[S, n, 2]` = (cos, sin).
fn rope_as_complex(r: &crate::nn::RopeFactors) -> candle_core::Result<Tensor> {
    let (c, s) = r.tables();
    Tensor::stack(&[c, s], 2)
}

/// Per-token view of grouped modulation rows: groups `[B, n, D]` → `[B, S, n, D]`.
fn expand_groups(m: &block::GroupedMod) -> candle_core::Result<Tensor> {
    let parts = m
        .groups()
        .iter()
        .map(|(len, t)| {
            let (b, n, d) = t.dims3()?;
            t.unsqueeze(1)?.broadcast_as((b, *len, n, d))
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    Tensor::cat(&parts, 1)
}

/// `Σ_j e[b,j]·valid[b,j] / max(Σ_j valid[b,j], 1)`.
///
/// # Shapes
/// `e [B, N]` → `[B]`.
fn masked_mean(e: &Tensor, valid: &[f32], b: usize, n: usize, dev: &Device) -> Result<Tensor> {
    let m = Tensor::from_vec(valid.to_vec(), (b, n), dev)?;
    let den: Vec<f32> = valid
        .chunks(n)
        .map(|r| r.iter().sum::<f32>().max(1.0))
        .collect();
    let den = Tensor::from_vec(den, b, dev)?;
    Ok((e.mul(&m)?.sum(1)? / den)?)
}

pub use crate::wam::normal;

fn randn(rng: &mut StdRng, shape: &[usize], dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| normal(rng)).collect();
    Ok(Tensor::from_vec(v, shape.to_vec(), dev)?)
}

impl WorldActionModel for FastWam {
    type Batch = FastWamBatch;
    type Draws = FlowDraws;
    type Observation = FastWamObservation;

    fn family(&self) -> &'static str {
        "fastwam"
    }
    fn action_width(&self) -> usize {
        self.cfg.action_dit_config.hidden_dim
    }
    fn action_horizon(&self) -> usize {
        self.cfg.action_horizon
    }
    fn action_dim(&self) -> usize {
        self.cfg.action_dit_config.action_dim
    }
    fn draw(&self, batch: &FastWamBatch, rng: &mut StdRng) -> Result<FlowDraws> {
        let b = batch.clean_latents.dim(0)?;
        let dev = &self.device;
        let noise_video = randn(rng, batch.clean_latents.dims(), dev)?;
        let u_video = (0..b).map(|_| rng.gen::<f32>()).collect();
        let noise_action = randn(rng, batch.action.dims(), dev)?;
        let u_action = (0..b).map(|_| rng.gen::<f32>()).collect();
        Ok(FlowDraws {
            noise_video,
            u_video,
            noise_action,
            u_action,
        })
    }
    fn training_forward(
        &self,
        batch: &FastWamBatch,
        draws: &FlowDraws,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<TrainOutput> {
        let o = self.training_loss(batch, draws, extra)?;
        Ok(TrainOutput {
            loss: o.loss_total,
            streams: vec![
                StreamLoss {
                    name: "video",
                    value: o.loss_video,
                },
                StreamLoss {
                    name: "action",
                    value: o.loss_action,
                },
            ],
            extra_hidden: o.forward.extra_hidden,
            pred_action: o.forward.pred_action,
        })
    }
    /// With `use_gradient_checkpointing: true` (video or action config) this recomputes the
    /// joint layers in the backward ([`FastWam::training_step_checkpointed`]).
    fn training_step(
        &self,
        batch: &FastWamBatch,
        draws: &FlowDraws,
        extra: Option<&ExtraActionTokens>,
        extra_vars: &[Var],
        extra_loss: Option<crate::wam::ExtraLoss>,
    ) -> Result<crate::wam::StepOutput> {
        if !self.gradient_checkpointing() {
            return crate::wam::plain_training_step(self, batch, draws, extra, extra_loss);
        }
        let s = self.training_step_checkpointed(batch, draws, extra, extra_vars, extra_loss)?;
        Ok(crate::wam::StepOutput {
            loss: s.loss_total,
            streams: vec![
                StreamLoss {
                    name: "video",
                    value: s.loss_video,
                },
                StreamLoss {
                    name: "action",
                    value: s.loss_action,
                },
            ],
            extra_loss: s.extra_loss,
            pred_action: s.pred_action,
            grads: s.grads,
        })
    }
    fn sample_actions(
        &self,
        obs: &FastWamObservation,
        noise: &Tensor,
        steps: usize,
        extra: Option<&ExtraActionTokens>,
    ) -> Result<Tensor> {
        Ok(self.infer_action(obs, noise, steps, extra)?.action)
    }
    fn trainable_vars(&self) -> Vec<(String, Var)> {
        self.named_vars()
    }
    /// `.pt` → the reference payload (`FastWAM.save_checkpoint` layout, model dtype);
    /// `.safetensors` → `mot.*` / `proprio_encoder.*` tensors.
    fn save_checkpoint(&self, path: &std::path::Path, step: i64) -> Result<()> {
        match path.extension().and_then(|e| e.to_str()) {
            Some("pt") | Some("pth") => {
                let dtype = if self.dtype == DType::F64 {
                    DType::F32
                } else {
                    self.dtype
                };
                checkpoint::save_payload(&self.state_dict(), step, dtype, path)
            }
            Some("safetensors") => checkpoint::save_safetensors(&self.state_dict(), path),
            _ => Err(WamError::Input(format!(
                "{}: use a .pt (reference payload) or .safetensors extension",
                path.display()
            ))),
        }
    }
}
