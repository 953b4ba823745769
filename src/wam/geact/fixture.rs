//! GE-Act reference-fixture cases (layout of `shared/fixtures/geact/`): `checkpoint/` (the tiny
//! DiT exactly as `save_pretrained` writes it), `<case>.json` (config, dims, every tensor's
//! meaning) and `<case>.safetensors` (`input.*`, `intermediate.*`, `output.*`, `grad.*`).
//! Used by `robust-wam parity` and the tests.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::config::GeActDitConfig;
use super::model::{ActionInputs, GeActDit, VideoInputs};
use crate::wam::parity::{compare, Comparison};
use crate::wam::{Result, WamError};

/// The case names, in the order `parity --case all` runs them.
pub const CASES: &[&str] = &[
    "joint_forward",
    "training_loss",
    "robust_training_loss",
    "action_sampling",
];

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
        self.json["dims"][key]
            .as_u64()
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

/// Run one case by name.
pub fn run_case(dir: &Path, case: &str, tol: f64, device: &Device) -> Result<Vec<Comparison>> {
    let fx = GeActFixture::load(dir, case, device)?;
    match case {
        "joint_forward" => run_joint_forward(&fx, tol),
        other => Err(WamError::Input(format!(
            "unknown GE-Act fixture case `{other}`; known: {CASES:?}"
        ))),
    }
}
