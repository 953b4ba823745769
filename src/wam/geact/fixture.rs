//! GE-Act reference-fixture cases (layout of `shared/fixtures/geact/`): `checkpoint/` (the tiny
//! DiT exactly as `save_pretrained` writes it), `<case>.json` (config, dims, every tensor's
//! meaning) and `<case>.safetensors` (`input.*`, `intermediate.*`, `output.*`, `grad.*`).
//! Used by `robust-wam parity` and the tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::GeActDitConfig;
use super::model::{ActionInputs, GeActDit, VideoInputs};
use super::wam::{GeAct, GeActBatch, GeActConfig, GeActDraws, GeActObservation};
use crate::wam::parity::{compare, compare_with, Comparison};
use crate::wam::WorldActionModel;
use crate::wam::{Result, WamError};

/// The case names, in the order `parity --case all` runs them.
pub const CASES: &[&str] = &[
    "joint_forward",
    "training_loss",
    "robust_training_loss",
    "action_sampling",
    "vae_encode",
];

/// True when `dir/checkpoint/config.json` is a GE-Act (LTX-Video transformer) config.
pub fn is_geact_fixture(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join("checkpoint/config.json"))
        .map(|t| t.contains("LTXVideoTransformer3DModel"))
        .unwrap_or(false)
}

/// The cases whose `<case>.json` and `<case>.safetensors` are in `dir`.
pub fn present_cases(dir: &Path) -> Vec<&'static str> {
    CASES
        .iter()
        .copied()
        .filter(|c| {
            dir.join(format!("{c}.json")).is_file()
                && dir.join(format!("{c}.safetensors")).is_file()
        })
        .collect()
}

/// A loaded GE-Act fixture case.
pub struct GeActFixture {
    /// Case name.
    pub name: String,
    /// The case JSON.
    pub json: serde_json::Value,
    /// The case tensors.
    pub tensors: HashMap<String, Tensor>,
    /// The fixture directory.
    pub dir: PathBuf,
    /// Where the models run.
    pub device: Device,
}

impl GeActFixture {
    /// Read `<dir>/<case>.json` and `<dir>/<case>.safetensors`.
    pub fn load(dir: &Path, case: &str, device: &Device) -> Result<Self> {
        let jp = dir.join(format!("{case}.json"));
        let sp = dir.join(format!("{case}.safetensors"));
        let js = std::fs::read_to_string(&jp).map_err(|source| WamError::Io {
            path: jp.display().to_string(),
            source,
        })?;
        let json: serde_json::Value = serde_json::from_str(&js)
            .map_err(|e| WamError::Config(format!("{}: {e}", jp.display())))?;
        let tensors =
            candle_core::safetensors::load(&sp, device).map_err(|e| WamError::Checkpoint {
                path: sp.display().to_string(),
                msg: e.to_string(),
            })?;
        Ok(Self {
            name: case.to_string(),
            json,
            tensors,
            dir: dir.to_path_buf(),
            device: device.clone(),
        })
    }

    /// A case tensor by name.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| WamError::Input(format!("fixture {}: no tensor `{name}`", self.name)))
    }

    /// A tensor's values as host f32 (flattened).
    pub fn f32s(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self
            .get(name)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// A `dims` entry of the JSON.
    pub fn dim(&self, key: &str) -> Result<usize> {
        let dims = &self.json["dims"];
        // `action_sampling` spells P as `n_prev`
        let v = if key == "P" && dims.get("P").is_none() {
            &dims["n_prev"]
        } else {
            &dims[key]
        };
        v.as_u64()
            .map(|v| v as usize)
            .ok_or_else(|| WamError::Config(format!("fixture {}: no dims.{key}", self.name)))
    }

    /// The DiT config: the JSON's `dit_config` (which carries the action-expert settings the
    /// checkpoint's `config.json` lacks).
    pub fn dit_config(&self) -> Result<GeActDitConfig> {
        let c = self.json["dit_config"].to_string();
        GeActDitConfig::from_json_str(&c, &format!("{}.json dit_config", self.name))
    }

    /// The tiny DiT from `checkpoint/` (its `config.json` merged with the action settings).
    pub fn model(&self, dtype: DType) -> Result<GeActDit> {
        let dir = self.dir.join("checkpoint");
        super::checkpoint::load_dir(&dir, Some(&self.dit_config()?), &self.device, dtype)
    }
}

fn check_all(
    out: &mut Vec<Comparison>,
    fx: &GeActFixture,
    pairs: &[(&str, &Tensor)],
    tol: f64,
) -> Result<()> {
    for (name, ours) in pairs {
        out.push(compare(name, ours, fx.get(name)?, tol)?);
    }
    Ok(())
}

/// `joint_forward`: one forward with a history state (video + action velocity, every block
/// output, the tables) and one without the state.
pub fn run_joint_forward(fx: &GeActFixture, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.model(DType::F32)?;
    let (v, f, h, w) = (fx.dim("V")?, fx.dim("F")?, fx.dim("h")?, fx.dim("w")?);
    let ts = fx.f32s("input.timestep")?;
    let vi = VideoInputs {
        latents: fx.get("input.hidden_states")?,
        timestep: &ts,
        text: fx.get("input.encoder_hidden_states")?,
        text_mask: fx.get("input.encoder_attention_mask")?,
        n_view: v,
        frames: f,
        height: h,
        width: w,
    };
    let at = fx.get("input.action_timestep")?;
    let t_first: Vec<f32> = at
        .narrow(1, 0, 1)?
        .flatten_all()?
        .to_dtype(DType::F32)?
        .to_vec1()?;
    let actions = fx.get("input.action_states")?;
    let state = fx.get("input.history_action_state")?;
    let (outs, pred_video) = model.video_forward(&vi, true)?;
    let cache = model.video_cache(&outs, v)?;
    let with_state = model.action_forward(
        &ActionInputs {
            actions,
            timestep: &t_first,
            state: Some(state),
            extra: None,
        },
        &cache,
    )?;
    let without = model.action_forward(
        &ActionInputs {
            actions,
            timestep: &t_first,
            state: None,
            extra: None,
        },
        &cache,
    )?;
    let rope = model.video_rope(f, h, w)?;
    let mut out = vec![];
    let pv = pred_video.expect("video head requested");
    let rc = rope
        .cos
        .unsqueeze(0)?
        .broadcast_as(fx.get("intermediate.video_rope.0")?.dims())?;
    let rs = rope
        .sin
        .unsqueeze(0)?
        .broadcast_as(fx.get("intermediate.video_rope.1")?.dims())?;
    let sa = fx.get("intermediate.action_rope.0")?.dim(1)?;
    let apos: Vec<Option<f32>> = (0..sa).map(|p| Some(p as f32)).collect();
    let ar = model.action_rope(&apos)?;
    let mut pairs: Vec<(String, Tensor)> = vec![
        ("output.pred_video".into(), pv),
        ("output.pred_action".into(), with_state.pred),
        ("output.pred_action_nostate".into(), without.pred),
        ("intermediate.video_rope.0".into(), rc),
        ("intermediate.video_rope.1".into(), rs),
        ("intermediate.action_rope.0".into(), ar.cos.unsqueeze(0)?),
        ("intermediate.action_rope.1".into(), ar.sin.unsqueeze(0)?),
        (
            "intermediate.caption_projection".into(),
            model.caption_projection(fx.get("input.encoder_hidden_states")?)?,
        ),
    ];
    for (i, o) in outs.iter().enumerate() {
        pairs.push((format!("intermediate.video_block_out.{i}"), o.clone()));
    }
    let refs: Vec<(&str, &Tensor)> = pairs.iter().map(|(n, t)| (n.as_str(), t)).collect();
    check_all(&mut out, fx, &refs, tol)?;
    Ok(out)
}

/// Gradient tolerances of the fixture README: atol 1e-5, rtol 1e-3.
pub const GRAD_ATOL: f64 = 1e-5;
/// See [`GRAD_ATOL`].
pub const GRAD_RTOL: f64 = 1e-3;

impl GeActFixture {
    /// The recipe around the fixture's DiT (LIBERO's YAML with the fixture's overrides).
    pub fn geact_config(&self) -> Result<GeActConfig> {
        let ov = &self.json["overrides"];
        Ok(GeActConfig {
            dit: self.dit_config()?,
            n_previous: self.dim("P")?,
            chunk: ov["chunk"].as_u64().unwrap_or(9) as usize,
            action_chunk: self.dim("T")?,
            action_dim: 7,
            add_state: true,
            noise_to_first_frame: ov["noise_to_first_frame"].as_f64().unwrap_or(0.01) as f32,
            caption_dropout_p: ov["caption_dropout_p"].as_f64().unwrap_or(0.0) as f32,
            num_inference_steps: 10,
            text_len: self.dim("L").unwrap_or(6),
            num_train_timesteps: 1000,
            latent_grid: [self.dim("h")?, self.dim("w")?],
            num_views: self.dim("V")?,
            sample_n_frames: 500,
            gradient_checkpointing: false,
        })
    }

    /// The fixture DiT wrapped with its recipe.
    pub fn geact(&self, dtype: DType) -> Result<GeAct> {
        GeAct::new(self.model(dtype)?, &self.geact_config()?)
    }

    /// The training batch and draws of `training_loss` / `robust_training_loss`.
    pub fn training_inputs(&self) -> Result<(GeActBatch, GeActDraws)> {
        let t = self.dim("T")?;
        let acts = self.get("input.actions")?;
        let n = acts.dim(1)?;
        let batch = GeActBatch {
            mem_latents: self.get("input.mem_latents")?.clone(),
            actions: acts.narrow(1, n - t, t)?,
            state: Some(self.get("input.state")?.clone()),
            text: self.get("input.prompt_embeds")?.clone(),
            text_mask: self.get("input.prompt_attention_mask")?.clone(),
            uncond_text: Some(self.get("input.uncond_prompt_embeds")?.clone()),
            n_view: self.dim("V")?,
        };
        let draws = GeActDraws {
            u_caption: self.f32s("input.u_caption_dropout")?,
            u_timestep: self.f32s("input.u_timestep")?,
            noise_actions: self.get("input.noise_actions")?.clone(),
            r_memory: self.f32s("input.r_memory_noise")?[0],
            noise_video: self.get("input.noise_video")?.clone(),
        };
        Ok((batch, draws))
    }
}

/// Every trainable tensor's gradient against `grad.<key>` (a tensor outside the graph compares
/// as zeros, as the fixture stores it), and the global norm over them.
pub fn compare_grads(
    fx: &GeActFixture,
    vars: &[(String, candle_core::Var)],
    grads: &candle_core::backprop::GradStore,
    out: &mut Vec<Comparison>,
) -> Result<f64> {
    let mut sq = 0f64;
    for (k, v) in vars {
        let want = fx.get(&format!("grad.{k}"))?;
        let g = match grads.get(v.as_tensor()) {
            Some(g) => g.clone(),
            None => want.zeros_like()?,
        };
        sq += g
            .to_dtype(DType::F64)?
            .sqr()?
            .sum_all()?
            .to_scalar::<f64>()?;
        out.push(compare_with(
            &format!("grad.{k}"),
            &g,
            want,
            GRAD_ATOL,
            GRAD_RTOL,
        )?);
    }
    Ok(sq.sqrt())
}

/// `training_loss`: one `Trainer.train()` step (loss, noisy inputs, every gradient).
pub fn run_training_loss(fx: &GeActFixture, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.geact(DType::F32)?;
    let (batch, draws) = fx.training_inputs()?;
    let o = model.training_loss(&batch, &draws, None)?;
    let grads = o.loss.backward()?;
    let mut out = vec![];
    let t_a: Vec<f32> = o
        .sigma_t
        .iter()
        .flat_map(|s| std::iter::repeat_n(s.1, model.action_horizon()))
        .collect();
    let t_a = Tensor::from_vec(t_a, (o.sigma_t.len(), model.action_horizon()), &fx.device)?;
    let t_ref = fx
        .get("intermediate.action_timestep")?
        .to_dtype(DType::F32)?;
    out.push(compare("intermediate.action_timestep", &t_a, &t_ref, 0.0)?);
    check_all(
        &mut out,
        fx,
        &[
            ("output.loss", &o.loss),
            ("intermediate.noisy_latents", &o.noisy_latents),
            ("intermediate.noisy_actions", &o.noisy_actions),
            ("intermediate.pred_action", &o.pred_action),
        ],
        tol,
    )?;
    let gn = compare_grads(fx, &model.trainable_vars(), &grads, &mut out)?;
    let gn = Tensor::new(gn as f32, &fx.device)?;
    out.push(compare(
        "output.grad_global_norm",
        &gn,
        fx.get("output.grad_global_norm")?,
        tol,
    )?);
    Ok(out)
}

/// `robust_training_loss`: the same step with K = 6 queries and the alignment head, run through
/// the Robust-WAM stage ([`crate::robust::training_step`]).
pub fn run_robust_training_loss(fx: &GeActFixture, tol: f64) -> Result<Vec<Comparison>> {
    use crate::robust::{self, RobustParams};
    let wrap = |e: robust::RobustError| WamError::Input(e.to_string());
    let model = fx.geact(DType::F32)?;
    let cfg = robust::fixture::case_config(&fx.json).map_err(wrap)?;
    cfg.validate().map_err(wrap)?;
    // FastWAM-style 0-indexed steps τ_j − 1 → GE-Act positions τ_j behind the state
    let want: Vec<f64> = fx.json["robust_wam"]["query_rope_positions"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
        .unwrap_or_default();
    let ours: Vec<f64> = cfg
        .query_positions(model.action_horizon())
        .iter()
        .map(|p| p.unwrap_or(f64::NAN) + 1.0)
        .collect();
    if ours != want {
        return Err(WamError::Input(format!(
            "query RoPE positions {ours:?} differ from the reference's {want:?}"
        )));
    }
    let mut tensors = std::collections::BTreeMap::new();
    for k in [
        robust::KEY_QUERIES,
        robust::KEY_HEAD_WEIGHT,
        robust::KEY_HEAD_BIAS,
    ] {
        tensors.insert(k.to_string(), fx.get(k)?.clone());
    }
    let params = RobustParams::from_tensors(&tensors, &cfg, model.action_width(), DType::F32)
        .map_err(wrap)?;
    let (batch, draws) = fx.training_inputs()?;
    let targets = fx.get("input.targets")?;
    let step = robust::training_step(&model, &cfg, Some(&params), &batch, &draws, Some(targets))
        .map_err(wrap)?;
    let mut out = vec![];
    let la = step.loss_align.clone().expect("K > 0");
    let action = step
        .streams
        .iter()
        .find(|(n, _)| *n == "action")
        .map(|(_, t)| t.clone())
        .ok_or_else(|| WamError::Input("no action loss".into()))?;
    let cos = step.cos.clone().expect("K > 0");
    check_all(
        &mut out,
        fx,
        &[
            ("output.loss_total", &step.loss_total),
            ("output.loss_action", &action),
            ("output.loss_align", &la),
            ("output.cos_per_query", &cos),
            ("output.pred_action", &step.pred_action),
        ],
        tol,
    )?;
    let h_ref = fx.get("intermediate.query_out")?;
    let a = params.align(h_ref, targets)?;
    out.push(compare(
        "intermediate.align_pred",
        &a.pred,
        fx.get("intermediate.align_pred")?,
        tol,
    )?);
    let mut vars = model.trainable_vars();
    vars.extend(params.named_vars());
    let gn = compare_grads(fx, &vars, &step.grads, &mut out)?;
    let gn = Tensor::new(gn as f32, &fx.device)?;
    out.push(compare(
        "output.grad_global_norm",
        &gn,
        fx.get("output.grad_global_norm")?,
        tol,
    )?);
    Ok(out)
}

/// `u8 / 255 · 2 − 1` in float32.
fn pixels(t: &Tensor) -> Result<Tensor> {
    Ok(((t.to_dtype(DType::F32)? / 255.0)? * 2.0)?.affine(1.0, -1.0)?)
}

/// `action_sampling`: `CustomPipeline.infer` from uint8 memory frames — each frame through the
/// LTX VAE as its own 1-frame clip (posterior mean, normalised) — through the sampler; every
/// step's input and velocity and the chunk.
pub fn run_action_sampling(fx: &GeActFixture, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.geact(DType::F32)?;
    let vae = super::vae::LtxVaeEncoder::from_dir(&fx.dir.join("vae"), &fx.device, DType::F32)?;
    let v = fx.dim("V")?;
    let p = fx.dim("P")?;
    let img = fx.get("input.images_uint8")?; // [(B V), 3, P, H, W]
    let (bv, _, _, hh, ww) = img.dims5()?;
    let frames = pixels(
        &img.permute((0, 2, 1, 3, 4))?
            .reshape((bv * p, 3, 1, hh, ww))?,
    )?;
    let post = vae.encode(&frames)?; // mean [(B V)·P, C, 1, h, w]
    let (_, c, _, h, w) = post.mean.dims5()?;
    let mem = vae
        .normalize(&post.mean)?
        .reshape((bv, p, c, h, w))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()?;
    let vn = fx.get("input.video_noise")?;
    let fut = vn.dim(2)? - p;
    let obs = GeActObservation {
        mem_latents: mem.clone(),
        video_noise: vn.narrow(2, p, fut)?.contiguous()?,
        state: Some(fx.get("input.history_action_state")?.clone()),
        text: fx.get("input.prompt_embeds")?.clone(),
        text_mask: fx.get("input.prompt_attention_mask")?.clone(),
        n_view: v,
    };
    let steps = fx.get("intermediate.timesteps")?.dim(0)?;
    let (action, trace) = model.sample(&obs, fx.get("input.action_noise")?, steps, None)?;
    let mut out = vec![];
    let fut_noise = vn.narrow(2, p, fut)?;
    let packed = super::wam::pack_latents(&Tensor::cat(&[&mem, &fut_noise], 2)?)?;
    let mut pairs: Vec<(String, Tensor)> = vec![
        ("output.action".into(), action),
        ("intermediate.vae_mode_raw".into(), post.mean.clone()),
        ("intermediate.video_hidden_states".into(), packed),
    ];
    for (i, (x, vel)) in trace.into_iter().enumerate() {
        pairs.push((format!("intermediate.step{i}.action_in"), x));
        pairs.push((format!("intermediate.step{i}.velocity"), vel));
    }
    let refs: Vec<(&str, &Tensor)> = pairs.iter().map(|(n, t)| (n.as_str(), t)).collect();
    check_all(&mut out, fx, &refs, tol)?;
    let (sig, ts) = super::wam::sampling_sigmas(steps, 1000);
    let n = sig.len();
    out.push(compare(
        "intermediate.sigmas",
        &Tensor::from_vec(sig, n, &fx.device)?,
        fx.get("intermediate.sigmas")?,
        0.0,
    )?);
    out.push(compare(
        "intermediate.timesteps",
        &Tensor::from_vec(ts, steps, &fx.device)?,
        fx.get("intermediate.timesteps")?,
        0.0,
    )?);
    Ok(out)
}

/// `vae_encode`: the tiny LTX VAE on a 9-frame clip and on single frames (posterior mean and
/// log-variance, normalised mean, a sample with the given noise, the packed tokens, the latent
/// statistics and every encoder stage).
pub fn run_vae_encode(fx: &GeActFixture, tol: f64) -> Result<Vec<Comparison>> {
    let enc = super::vae::LtxVaeEncoder::from_dir(&fx.dir.join("vae"), &fx.device, DType::F32)?;
    let clip = pixels(fx.get("input.clip_uint8")?)?;
    let frames = pixels(fx.get("input.images_uint8")?)?;
    let (post, trace) = enc.encode_traced(&clip)?;
    let norm = enc.normalize(&post.mean)?;
    let sample = enc.sample(&post, fx.get("input.sample_noise")?)?;
    let (lm, ls) = enc.latent_stats()?;
    let mut pairs: Vec<(String, Tensor)> = vec![
        ("output.clip_mean".into(), post.mean.clone()),
        ("output.clip_logvar".into(), post.logvar.clone()),
        ("output.clip_mean_normalised".into(), norm.clone()),
        (
            "output.clip_sample_normalised".into(),
            enc.normalize(&sample)?,
        ),
        (
            "output.clip_mean_normalised_packed".into(),
            super::wam::pack_latents(&norm)?,
        ),
        (
            "output.images_mean_normalised".into(),
            enc.encode_frames_normalized_mean(&frames)?,
        ),
        ("const.latents_mean".into(), lm),
        ("const.latents_std".into(), ls),
        ("intermediate.encoder_out".into(), trace.encoder_out.clone()),
        ("intermediate.clip.conv_in".into(), trace.conv_in.clone()),
        (
            "intermediate.clip.mid_block".into(),
            trace.mid_block.clone(),
        ),
    ];
    for (i, t) in trace.down_blocks.iter().enumerate() {
        pairs.push((format!("intermediate.clip.down_block.{i}"), t.clone()));
    }
    let refs: Vec<(&str, &Tensor)> = pairs.iter().map(|(n, t)| (n.as_str(), t)).collect();
    let mut out = vec![];
    check_all(&mut out, fx, &refs, tol)?;
    Ok(out)
}

/// Run one case by name.
pub fn run_case(dir: &Path, case: &str, tol: f64, device: &Device) -> Result<Vec<Comparison>> {
    let fx = GeActFixture::load(dir, case, device)?;
    match case {
        "joint_forward" => run_joint_forward(&fx, tol),
        "training_loss" => run_training_loss(&fx, tol),
        "robust_training_loss" => run_robust_training_loss(&fx, tol),
        "action_sampling" => run_action_sampling(&fx, tol),
        "vae_encode" => run_vae_encode(&fx, tol),
        other => Err(WamError::Input(format!(
            "unknown GE-Act fixture case `{other}`; known: {CASES:?}"
        ))),
    }
}
