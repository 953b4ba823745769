//! Reference-fixture cases (layout of `shared/fixtures/fastwam/`): a weights file
//! (`fastwam_weights.safetensors`), a case JSON with the config, and a case safetensors with
//! `input.*`, `output.*`, `intermediate.*` and `grad.*` tensors. Used by `robust-wam parity` and
//! the tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::FastWamConfig;
use super::{FastWam, FastWamBatch, FastWamObservation, FlowDraws, MotInputs, Trace};
use crate::wam::{Result, WamError};

pub use crate::wam::parity::{compare, Comparison};

/// A loaded fixture case.
pub struct FixtureCase {
    /// Case name (`mot_forward`, …).
    pub name: String,
    /// Model config from the case JSON (None for `vae_encode`, which has only a VAE config).
    pub config: Option<FastWamConfig>,
    /// The case JSON.
    pub json: serde_json::Value,
    /// The case tensors.
    pub tensors: HashMap<String, Tensor>,
    /// The weights file path.
    pub weights_path: PathBuf,
    /// Where the case tensors live and the models run.
    pub device: Device,
}

impl FixtureCase {
    /// Read `<dir>/<case>.json` and `<dir>/<case>.safetensors` (CPU).
    pub fn load(dir: &Path, case: &str) -> Result<Self> {
        Self::load_on(dir, case, &Device::Cpu)
    }

    /// [`Self::load`] with the case tensors on `device` (models built from it run there).
    pub fn load_on(dir: &Path, case: &str, device: &Device) -> Result<Self> {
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
        let config = if json.get("video_dit_config").is_some() {
            Some(FastWamConfig::from_fixture_json(&json)?)
        } else {
            None
        };
        Ok(Self {
            name: case.to_string(),
            config,
            json,
            tensors,
            weights_path: dir.join("fastwam_weights.safetensors"),
            device: device.clone(),
        })
    }

    /// A case tensor by name.
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| WamError::Input(format!("fixture {}: no tensor `{name}`", self.name)))
    }

    /// A 1-D float tensor as host values.
    pub fn get_f32s(&self, name: &str) -> Result<Vec<f32>> {
        Ok(self
            .get(name)?
            .to_dtype(DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()?)
    }

    /// The DiT config, or an error for cases without one.
    pub fn dit_config(&self) -> Result<&FastWamConfig> {
        self.config.as_ref().ok_or_else(|| {
            WamError::Config(format!(
                "fixture {}: the JSON has no video_dit_config",
                self.name
            ))
        })
    }

    /// Load the shared weights into a model (f32, on the case's device).
    pub fn model(&self) -> Result<FastWam> {
        let ck = super::checkpoint::read_checkpoint(&self.weights_path)?;
        FastWam::from_tensors(
            self.dit_config()?,
            ck.tensors,
            &self.weights_path.display().to_string(),
            &self.device,
            DType::F32,
        )
    }

    /// The `vae_encode` case's encoder: its `vae_config` and `model.*` weights, on the case's
    /// device.
    pub fn vae_encoder(&self) -> Result<super::vae::WanVaeEncoder> {
        use super::vae::{VaeConfig, WanVaeEncoder};
        let vc = &self.json["vae_config"];
        let num = |k: &str| -> Result<usize> {
            vc.get(k)
                .and_then(|v| v.as_u64())
                .map(|v| v as usize)
                .ok_or_else(|| WamError::Config(format!("vae_encode.json: vae_config.{k} missing")))
        };
        let cfg = VaeConfig {
            dim: num("dim")?,
            z_dim: num("z_dim")?,
            dim_mult: serde_json::from_value(vc["dim_mult"].clone())
                .map_err(|e| WamError::Config(format!("vae_config.dim_mult: {e}")))?,
            num_res_blocks: num("num_res_blocks")?,
            temperal_downsample: serde_json::from_value(vc["temperal_downsample"].clone())
                .map_err(|e| WamError::Config(format!("vae_config.temperal_downsample: {e}")))?,
        };
        let weights: HashMap<String, Tensor> = self
            .tensors
            .iter()
            .filter(|(k, _)| k.starts_with("model."))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        WanVaeEncoder::from_tensors(&cfg, weights, "vae_encode.safetensors", &self.device)
    }

    /// [`Self::model`], panicking with the error (for tests).
    pub fn load_model_checked(&self) -> FastWam {
        self.model()
            .unwrap_or_else(|e| panic!("fixture {}: {e}", self.name))
    }

    /// The `training_loss` batch and draws from `input.*`.
    pub fn training_inputs(&self) -> Result<(FastWamBatch, FlowDraws)> {
        let batch = FastWamBatch {
            clean_latents: self.get("input.clean_latents")?.clone(),
            action: self.get("input.action")?.clone(),
            context: self.get("input.context")?.clone(),
            context_mask: self.get("input.context_mask")?.clone(),
            proprio: self.get("input.proprio")?.clone(),
            image_is_pad: Some(self.get("input.image_is_pad")?.clone()),
            action_is_pad: Some(self.get("input.action_is_pad")?.clone()),
        };
        let draws = FlowDraws {
            noise_video: self.get("input.noise_video")?.clone(),
            u_video: self.get_f32s("input.u_video")?,
            noise_action: self.get("input.noise_action")?.clone(),
            u_action: self.get_f32s("input.u_action")?,
        };
        Ok((batch, draws))
    }
}

/// The cases `robust-wam parity` knows.
pub const CASES: &[&str] = &[
    "mot_forward",
    "training_loss",
    "action_sampling",
    "vae_encode",
];

/// Run a case on the CPU and compare every output (and, for `training_loss`, every gradient).
pub fn run_case(dir: &Path, case: &str, tol: f64) -> Result<Vec<Comparison>> {
    run_case_on(dir, case, tol, &Device::Cpu)
}

/// [`run_case`] with the model and the case tensors on `device`.
pub fn run_case_on(dir: &Path, case: &str, tol: f64, device: &Device) -> Result<Vec<Comparison>> {
    let load = || FixtureCase::load_on(dir, case, device);
    match case {
        "mot_forward" => run_mot_forward(&load()?, tol),
        "training_loss" => run_training_loss(&load()?, tol),
        "action_sampling" => run_action_sampling(&load()?, tol),
        "vae_encode" => run_vae_encode(&load()?, tol),
        "robust_training_loss" | "robust_ablation_no_temporal_pe" => Err(WamError::Input(format!(
            "case `{case}` checks the Robust-WAM objective (queries + alignment head), which the \
             Robust-WAM stage runs; this command runs the FastWAM cases {CASES:?}"
        ))),
        other => Err(WamError::Input(format!(
            "unknown case `{other}`; known cases: {CASES:?}"
        ))),
    }
}

fn run_mot_forward(fx: &FixtureCase, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.model()?;
    let inp = MotInputs {
        latents_video: fx.get("input.latents_video")?.clone(),
        timestep_video: fx.get_f32s("input.timestep_video")?,
        latents_action: fx.get("input.latents_action")?.clone(),
        timestep_action: fx.get_f32s("input.timestep_action")?,
        context: fx.get("input.context")?.clone(),
        context_mask: fx.get("input.context_mask")?.clone(),
        proprio: fx.get("input.proprio")?.clone(),
    };
    let mut trace = Trace::new();
    let out = model.forward(&inp, None, Some(&mut trace))?;
    let mut res = vec![
        compare(
            "output.pred_video",
            &out.pred_video,
            fx.get("output.pred_video")?,
            tol,
        )?,
        compare(
            "output.pred_action",
            &out.pred_action,
            fx.get("output.pred_action")?,
            tol,
        )?,
    ];
    for (k, v) in &trace {
        if let Some(r) = fx.tensors.get(k) {
            res.push(compare(k, v, r, tol)?);
        }
    }
    Ok(res)
}

fn run_training_loss(fx: &FixtureCase, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.model()?;
    let (batch, draws) = fx.training_inputs()?;
    let out = model.training_loss(&batch, &draws, None)?;
    let grads = out.loss_total.backward()?;
    let scalar = |v: &[f32]| Tensor::new(v, &Device::Cpu);
    let mut res = vec![
        compare(
            "output.loss_total",
            &out.loss_total,
            fx.get("output.loss_total")?,
            tol,
        )?,
        compare(
            "output.loss_dict.loss_video",
            &out.loss_video,
            fx.get("output.loss_dict.loss_video")?,
            tol,
        )?,
        compare(
            "output.loss_dict.loss_action",
            &out.loss_action,
            fx.get("output.loss_dict.loss_action")?,
            tol,
        )?,
        compare(
            "intermediate.timestep_video",
            &scalar(&out.timestep_video)?,
            fx.get("intermediate.timestep_video")?,
            tol,
        )?,
        compare(
            "intermediate.timestep_action",
            &scalar(&out.timestep_action)?,
            fx.get("intermediate.timestep_action")?,
            tol,
        )?,
        compare(
            "intermediate.pred_video_full",
            &out.forward.pred_video,
            fx.get("intermediate.pred_video_full")?,
            tol,
        )?,
        compare(
            "intermediate.pred_action",
            &out.forward.pred_action,
            fx.get("intermediate.pred_action")?,
            tol,
        )?,
    ];
    let mut sq = 0f64;
    let mut missing = vec![];
    for (k, var) in model.named_vars() {
        let want = fx.get(&format!("grad.{k}"))?;
        match grads.get(var.as_tensor()) {
            Some(g) => {
                sq += g
                    .to_dtype(DType::F64)?
                    .sqr()?
                    .sum_all()?
                    .to_scalar::<f64>()?;
                res.push(compare(&format!("grad.{k}"), g, want, tol)?);
            }
            None => missing.push(k),
        }
    }
    if !missing.is_empty() {
        return Err(WamError::Input(format!("no gradient reached: {missing:?}")));
    }
    let norm = Tensor::new(sq.sqrt() as f32, &Device::Cpu)?;
    res.push(compare(
        "output.grad_global_norm",
        &norm,
        fx.get("output.grad_global_norm")?,
        tol,
    )?);
    Ok(res)
}

fn run_action_sampling(fx: &FixtureCase, tol: f64) -> Result<Vec<Comparison>> {
    let model = fx.model()?;
    let obs = FastWamObservation {
        first_frame_latents: fx.get("input.first_frame_latents")?.clone(),
        context: fx.get("input.context")?.clone(),
        context_mask: fx.get("input.context_mask")?.clone(),
        proprio: fx.get("input.proprio")?.clone(),
    };
    let steps = fx
        .json
        .get("num_inference_steps")
        .and_then(|v| v.as_u64())
        .unwrap_or(10) as usize;
    let out = model.infer_action(&obs, fx.get("input.initial_noise")?, steps, None)?;
    let dev = Device::Cpu;
    let mut res = vec![
        compare(
            "output.action",
            &out.action.squeeze(0)?,
            fx.get("output.action")?,
            tol,
        )?,
        compare(
            "intermediate.schedule.timesteps",
            &Tensor::new(out.timesteps.as_slice(), &dev)?,
            fx.get("intermediate.schedule.timesteps")?,
            tol,
        )?,
        compare(
            "intermediate.schedule.deltas",
            &Tensor::new(out.deltas.as_slice(), &dev)?,
            fx.get("intermediate.schedule.deltas")?,
            tol,
        )?,
        compare(
            "intermediate.steps.latents_in",
            &Tensor::stack(&out.latents_in, 0)?,
            fx.get("intermediate.steps.latents_in")?,
            tol,
        )?,
        compare(
            "intermediate.steps.pred",
            &Tensor::stack(&out.preds, 0)?,
            fx.get("intermediate.steps.pred")?,
            tol,
        )?,
    ];
    for (i, (k, v)) in out.cache.iter().enumerate() {
        res.push(compare(
            &format!("intermediate.kv_cache.layer{i}.k"),
            k,
            fx.get(&format!("intermediate.kv_cache.layer{i}.k"))?,
            tol,
        )?);
        res.push(compare(
            &format!("intermediate.kv_cache.layer{i}.v"),
            v,
            fx.get(&format!("intermediate.kv_cache.layer{i}.v"))?,
            tol,
        )?);
    }
    Ok(res)
}

fn run_vae_encode(fx: &FixtureCase, tol: f64) -> Result<Vec<Comparison>> {
    use super::vae::{LATENTS_MEAN, LATENTS_STD};
    let enc = fx.vae_encoder()?;
    let out = enc.encode(fx.get("input.video")?)?;
    let img = enc.encode_image(fx.get("input.image")?)?;
    let dev = Device::Cpu;
    Ok(vec![
        compare(
            "output.latents_video",
            &out.latents,
            fx.get("output.latents_video")?,
            tol,
        )?,
        compare(
            "output.latents_image",
            &img,
            fx.get("output.latents_image")?,
            tol,
        )?,
        compare(
            "intermediate.video.encoder_out",
            &out.encoder_out,
            fx.get("intermediate.video.encoder_out")?,
            tol,
        )?,
        compare(
            "intermediate.video.mu_logvar_raw",
            &out.mu_logvar,
            fx.get("intermediate.video.mu_logvar_raw")?,
            tol,
        )?,
        compare(
            "const.latents_mean",
            &Tensor::new(&LATENTS_MEAN, &dev)?,
            fx.get("const.latents_mean")?,
            tol,
        )?,
        compare(
            "const.latents_std",
            &Tensor::new(&LATENTS_STD, &dev)?,
            fx.get("const.latents_std")?,
            tol,
        )?,
    ])
}
