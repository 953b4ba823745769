//! AdamW with savable state, the cosine learning-rate schedule with linear warm-up and a floor,
//! and global gradient-norm clipping. The defaults are the first family's recipe (AdamW lr
//! 1e-4, betas (0.9, 0.95), weight decay 1e-2, cosine with 5 % warm-up and a 1 % floor, clip
//! 1.0); a constant schedule after a fixed warm-up is `min_lr_ratio: 1.0` with `warmup_steps`.
//!
//! The update follows `torch.optim.AdamW` (single-tensor path, no amsgrad) operation by
//! operation:
//!
//! ```text
//! step += 1
//! p ← p·(1 − lr·wd)                       (decoupled weight decay)
//! m ← m + (g − m)·(1 − β1)                (exp_avg.lerp_)
//! v ← v·β2 + (1 − β2)·g²
//! p ← p − (lr / (1 − β1^step)) · m / (√v / √(1 − β2^step) + ε)
//! ```
//!
//! Mixed precision (the reference's `mixed_precision: bf16` under DeepSpeed): a parameter held
//! in a half dtype (bf16/f16, the *compute* weights the forward and backward run on) gets an f32
//! *master* copy here; its gradient is cast to f32, scaled by the clip coefficient in f32, the
//! update above runs on the f32 master with f32 moments, and the compute weights are then written
//! from the master (rounded to the half dtype). f32 and f64 parameters are their own master, with
//! moments in their dtype: such runs take exactly the steps they always did.
//!
//! With `optim.offload: host` the masters and moments live in host memory (the CPU) and the
//! update runs there; only the half-precision compute weights and gradients stay on the device
//! (ZeRO-Offload's split). The numbers are the same as without offload on the same device kind.
//!
//! The state (step, m and v per named parameter, and the f32 master of every half-precision
//! parameter) saves to and loads from safetensors exactly, so a resumed run takes bit-identical
//! steps.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Errors of the optimiser.
#[derive(Debug, thiserror::Error)]
pub enum OptimError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// A saved state does not fit the parameters.
    #[error("optimizer state {path}: {msg}")]
    State {
        /// The state file.
        path: String,
        /// What does not fit.
        msg: String,
    },
    /// The state file could not be written.
    #[error("{path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A hyper-parameter is invalid (names the key).
    #[error("invalid optimizer setting `{key}`: {msg}")]
    Config {
        /// The config key.
        key: &'static str,
        /// What is wrong.
        msg: String,
    },
}

/// Result with [`OptimError`].
pub type Result<T> = std::result::Result<T, OptimError>;

fn d_lr() -> f64 {
    1e-4
}
fn d_betas() -> (f64, f64) {
    (0.9, 0.95)
}
fn d_eps() -> f64 {
    1e-8
}
fn d_wd() -> f64 {
    1e-2
}
fn d_warmup() -> f64 {
    0.05
}
fn d_floor() -> f64 {
    0.01
}
fn d_clip() -> Option<f64> {
    Some(1.0)
}

/// Where the optimiser state (f32 masters and moments) lives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Offload {
    /// On the parameters' device.
    #[default]
    None,
    /// In host memory; the update runs on the CPU (gradients go down, compute weights come back).
    Host,
}

/// The optimiser section of a finetune config (defaults: the first family's recipe).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Peak learning rate.
    #[serde(default = "d_lr")]
    pub lr: f64,
    /// (β1, β2).
    #[serde(default = "d_betas")]
    pub betas: (f64, f64),
    /// ε.
    #[serde(default = "d_eps")]
    pub eps: f64,
    /// Decoupled weight decay.
    #[serde(default = "d_wd")]
    pub weight_decay: f64,
    /// Warm-up length as a fraction of the total steps.
    #[serde(default = "d_warmup")]
    pub warmup_ratio: f64,
    /// Warm-up length in optimiser steps (overrides `warmup_ratio`; a recipe with a fixed
    /// warm-up, e.g. 1000 steps of `constant_with_warmup`). `null`: `warmup_ratio`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warmup_steps: Option<u64>,
    /// Floor of the cosine as a fraction of `lr`.
    #[serde(default = "d_floor")]
    pub min_lr_ratio: f64,
    /// Global gradient-norm clip (`null` = none).
    #[serde(default = "d_clip")]
    pub grad_clip: Option<f64>,
    /// Where the masters and moments live (`none`: the parameters' device; `host`: CPU memory).
    #[serde(default)]
    pub offload: Offload,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: d_lr(),
            betas: d_betas(),
            eps: d_eps(),
            weight_decay: d_wd(),
            warmup_ratio: d_warmup(),
            warmup_steps: None,
            min_lr_ratio: d_floor(),
            grad_clip: d_clip(),
            offload: Offload::None,
        }
    }
}

impl OptimConfig {
    /// Check ranges; errors name the key.
    pub fn validate(&self) -> Result<()> {
        let bad = |key, msg: String| Err(OptimError::Config { key, msg });
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("optim.lr", format!("must be > 0, got {}", self.lr));
        }
        let (b1, b2) = self.betas;
        if !((0.0..1.0).contains(&b1) && (0.0..1.0).contains(&b2)) {
            return bad(
                "optim.betas",
                format!("each must be in [0, 1), got ({b1}, {b2})"),
            );
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return bad("optim.eps", format!("must be > 0, got {}", self.eps));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(
                "optim.weight_decay",
                format!("must be ≥ 0, got {}", self.weight_decay),
            );
        }
        if !(0.0..1.0).contains(&self.warmup_ratio) {
            return bad(
                "optim.warmup_ratio",
                format!("must be in [0, 1), got {}", self.warmup_ratio),
            );
        }
        if !(0.0..=1.0).contains(&self.min_lr_ratio) {
            return bad(
                "optim.min_lr_ratio",
                format!("must be in [0, 1], got {}", self.min_lr_ratio),
            );
        }
        if let Some(c) = self.grad_clip {
            if !(c.is_finite() && c > 0.0) {
                return bad("optim.grad_clip", format!("must be > 0 or null, got {c}"));
            }
        }
        Ok(())
    }
}

/// Cosine schedule with linear warm-up and a floor.
///
/// `warmup = warmup_steps`, or `round(warmup_ratio · total)`. The step with 0-indexed number `s` uses
/// `lr · f(s)` with `f(s) = (s + 1) / warmup` for `s < warmup` (the first step already moves),
/// then `f(s) = r + (1 − r) · ½(1 + cos(π · p))`, `p = (s − warmup) / max(1, total − warmup)`,
/// clamped to `p ≤ 1`, `r = min_lr_ratio`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosineSchedule {
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up steps.
    pub warmup: u64,
    /// Total steps.
    pub total: u64,
    /// Floor as a fraction of `lr`.
    pub min_ratio: f64,
}

impl CosineSchedule {
    /// The schedule of `cfg` over `total` steps.
    pub fn new(cfg: &OptimConfig, total: u64) -> Self {
        Self {
            lr: cfg.lr,
            warmup: cfg
                .warmup_steps
                .unwrap_or_else(|| (cfg.warmup_ratio * total as f64).round() as u64),
            total,
            min_ratio: cfg.min_lr_ratio,
        }
    }

    /// The learning rate of 0-indexed step `s`.
    pub fn lr_at(&self, s: u64) -> f64 {
        if s < self.warmup {
            return self.lr * (s + 1) as f64 / self.warmup as f64;
        }
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        let p = ((s - self.warmup) as f64 / span).min(1.0);
        let r = self.min_ratio;
        self.lr * (r + (1.0 - r) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()))
    }
}

/// `torch.nn.utils.clip_grad_norm_(params, max_norm)`: the global L2 norm over all gradients
/// (computed in f64), and every gradient scaled by `min(1, max_norm / (norm + 1e-6))` when that
/// is below 1. Returns the norm before clipping. Parameters without a gradient are skipped.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[(String, Var)], max_norm: f64) -> Result<f64> {
    let norm = grad_norm(grads, vars)?;
    if let Some(coef) = clip_coefficient(norm, max_norm) {
        for (_, v) in vars {
            if let Some(g) = grads.get(v.as_tensor()) {
                let scaled = (g * coef)?;
                grads.insert(v.as_tensor(), scaled);
            }
        }
    }
    Ok(norm)
}

/// The global L2 norm of the gradients of `vars` (f64).
pub fn grad_norm(grads: &GradStore, vars: &[(String, Var)]) -> Result<f64> {
    let mut sq = 0f64;
    for (_, v) in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
    }
    Ok(sq.sqrt())
}

/// The dtype of the master and moments of a parameter held in `dtype`: f32 for half types,
/// the parameter's own dtype otherwise.
pub fn state_dtype(dtype: DType) -> DType {
    match dtype {
        DType::BF16 | DType::F16 => DType::F32,
        d => d,
    }
}

/// One parameter's optimiser state.
struct Slot {
    /// The f32 master weights: for half-precision parameters, and for every parameter when the
    /// state is offloaded (then a copy of an f32 parameter). None: the parameter is its own.
    master: Option<Tensor>,
    m: Tensor,
    v: Tensor,
}

/// The factor `clip_grad_norm_` scales every gradient by for global norm `norm`:
/// `max_norm / (norm + 1e-6)` when that is below 1, else None (no scaling).
pub fn clip_coefficient(norm: f64, max_norm: f64) -> Option<f64> {
    let coef = max_norm / (norm + 1e-6);
    (coef < 1.0).then_some(coef)
}

/// AdamW over named parameters, with state that can be saved and restored exactly.
pub struct AdamW {
    cfg: OptimConfig,
    vars: Vec<(String, Var)>,
    step: u64,
    slots: Vec<Slot>,
}

impl AdamW {
    /// A fresh optimiser (step 0, zero moments; f32 masters copied from half-precision
    /// parameters; all on the host with `offload: host`).
    pub fn new(vars: Vec<(String, Var)>, cfg: OptimConfig) -> Result<Self> {
        cfg.validate()?;
        let slots = vars
            .iter()
            .map(|(_, v)| Self::fresh_slot(&cfg, v))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg,
            vars,
            step: 0,
            slots,
        })
    }

    fn state_device(cfg: &OptimConfig, var: &Var) -> Device {
        match cfg.offload {
            Offload::None => var.device().clone(),
            Offload::Host => Device::Cpu,
        }
    }

    /// True when the parameter needs a separate master (half dtype or offloaded state).
    fn has_master(cfg: &OptimConfig, var: &Var) -> bool {
        state_dtype(var.dtype()) != var.dtype() || cfg.offload == Offload::Host
    }

    /// The parameter's value as master weights (f32 for half dtypes, on the state device).
    fn master_of(cfg: &OptimConfig, var: &Var) -> Result<Tensor> {
        let dev = Self::state_device(cfg, var);
        Ok(var
            .as_tensor()
            .detach()
            .to_device(&dev)?
            .to_dtype(state_dtype(var.dtype()))?
            .copy()?)
    }

    fn fresh_slot(cfg: &OptimConfig, var: &Var) -> Result<Slot> {
        let master = if Self::has_master(cfg, var) {
            Some(Self::master_of(cfg, var)?)
        } else {
            None
        };
        let m = match &master {
            Some(t) => t.zeros_like()?,
            None => var.as_tensor().zeros_like()?,
        };
        let v = m.clone();
        Ok(Slot { master, m, v })
    }

    /// Steps taken so far.
    pub fn step_count(&self) -> u64 {
        self.step
    }

    /// The parameters, in order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &OptimConfig {
        &self.cfg
    }

    /// The f32 master weights of the named parameter, when it has one.
    pub fn master(&self, name: &str) -> Option<&Tensor> {
        let i = self.vars.iter().position(|(n, _)| n == name)?;
        self.slots[i].master.as_ref()
    }

    /// One AdamW step at learning rate `lr`. A parameter without a gradient is left alone
    /// (as PyTorch skips a parameter whose `.grad` is None), its moments unchanged.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step_scaled(grads, lr, None)
    }

    /// [`AdamW::step`] with every gradient multiplied by `scale` first, in the state dtype (f32
    /// for half-precision parameters): the clip coefficient of [`clip_coefficient`].
    pub fn step_scaled(&mut self, grads: &GradStore, lr: f64, scale: Option<f64>) -> Result<()> {
        self.step += 1;
        let (b1, b2) = self.cfg.betas;
        let t = self.step as i32;
        let bc1 = 1.0 - b1.powi(t);
        let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
        let step_size = lr / bc1;
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let slot = &mut self.slots[i];
            let g = g
                .to_device(slot.m.device())?
                .to_dtype(state_dtype(var.dtype()))?;
            let g = match scale {
                Some(c) => (g * c)?,
                None => g,
            };
            let p = match &slot.master {
                Some(mw) => mw.clone(),
                None => var.as_tensor().detach(),
            };
            let p = if self.cfg.weight_decay != 0.0 {
                (p * (1.0 - lr * self.cfg.weight_decay))?
            } else {
                p
            };
            let m = (&slot.m + ((&g - &slot.m)? * (1.0 - b1))?)?;
            let v = ((&slot.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let denom = ((v.sqrt()? / bc2_sqrt)? + self.cfg.eps)?;
            let upd = ((&m / denom)? * step_size)?;
            let p = (p - upd)?;
            match &mut slot.master {
                Some(mw) => {
                    var.set(&p.to_dtype(var.dtype())?.to_device(var.device())?)?;
                    *mw = p;
                }
                None => var.set(&p)?,
            }
            slot.m = m;
            slot.v = v;
        }
        Ok(())
    }

    /// The state as tensors: `adamw.step` (i64 `[1]`), `adamw.m.<name>`, `adamw.v.<name>`, and
    /// `adamw.master.<name>` (f32) for every half-precision parameter.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        out.insert(
            "adamw.step".to_string(),
            Tensor::new(&[self.step as i64], &Device::Cpu)?,
        );
        for ((name, var), slot) in self.vars.iter().zip(&self.slots) {
            out.insert(format!("adamw.m.{name}"), slot.m.clone());
            out.insert(format!("adamw.v.{name}"), slot.v.clone());
            if let Some(mw) = &slot.master {
                if state_dtype(var.dtype()) != var.dtype() {
                    out.insert(format!("adamw.master.{name}"), mw.clone());
                }
            }
        }
        Ok(out)
    }

    /// Write the state to a safetensors file.
    pub fn save(&self, path: &Path) -> Result<()> {
        let t: HashMap<String, Tensor> = self.state_tensors()?.into_iter().collect();
        crate::util::write_safetensors(path, &t, None).map_err(|source| OptimError::Write {
            path: path.display().to_string(),
            source,
        })?;
        Ok(())
    }

    /// Restore the state from tensors written by [`AdamW::state_tensors`]; every parameter must
    /// have its moments (and, for a half-precision parameter, its master) with its shape and
    /// state dtype, and no other tensor may be present. A half-precision parameter is then
    /// rewritten from its master; the master of an offloaded f32 parameter is copied from it.
    pub fn load_state(&mut self, mut t: HashMap<String, Tensor>, origin: &str) -> Result<()> {
        let err = |msg: String| OptimError::State {
            path: origin.to_string(),
            msg,
        };
        let step = t
            .remove("adamw.step")
            .ok_or_else(|| err("missing `adamw.step`".into()))?
            .to_vec1::<i64>()?;
        let step = *step
            .first()
            .ok_or_else(|| err("empty `adamw.step`".into()))?;
        let mut slots = Vec::with_capacity(self.vars.len());
        for (name, var) in &self.vars {
            let sd = state_dtype(var.dtype());
            let dev = Self::state_device(&self.cfg, var);
            let mut take = |kind: &str| -> Result<Tensor> {
                let key = format!("adamw.{kind}.{name}");
                let x = t.remove(&key).ok_or_else(|| {
                    let hint = if kind == "master" {
                        " (the state was written by a run in another dtype?)"
                    } else {
                        " (the state is of another model?)"
                    };
                    err(format!("missing `{key}`{hint}"))
                })?;
                if x.dims() != var.dims() || x.dtype() != sd {
                    return Err(err(format!(
                        "`{key}` is {:?} {:?}, expected {:?} {:?} (the parameter is {:?})",
                        x.dims(),
                        x.dtype(),
                        var.dims(),
                        sd,
                        var.dtype()
                    )));
                }
                Ok(x.to_device(&dev)?)
            };
            let m = take("m")?;
            let v = take("v")?;
            let master = if sd != var.dtype() {
                Some(take("master")?)
            } else if self.cfg.offload == Offload::Host {
                Some(Self::master_of(&self.cfg, var)?)
            } else {
                None
            };
            slots.push(Slot { master, m, v });
        }
        if let Some(k) = t.keys().next() {
            return Err(err(format!(
                "unexpected `{k}` ({} extra tensors): the state belongs to a different parameter \
                 set or dtype",
                t.len()
            )));
        }
        for ((_, var), slot) in self.vars.iter().zip(&slots) {
            if let Some(mw) = &slot.master {
                if state_dtype(var.dtype()) != var.dtype() {
                    var.set(&mw.to_dtype(var.dtype())?.to_device(var.device())?)?;
                }
            }
        }
        self.step = step as u64;
        self.slots = slots;
        Ok(())
    }

    /// Read the state from a safetensors file written by [`AdamW::save`].
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let t = candle_core::safetensors::load(path, &Device::Cpu)?;
        self.load_state(t, &path.display().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn var(x: &[f32]) -> Var {
        Var::from_tensor(&Tensor::new(x, &Device::Cpu).unwrap()).unwrap()
    }

    fn grads_for(v: &Var, g: &[f32]) -> GradStore {
        // loss = Σ g_i·p_i has gradient g
        let gt = Tensor::new(g, &Device::Cpu).unwrap();
        (v.as_tensor() * gt)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap()
    }

    /// The PyTorch AdamW formula in f64, for one scalar parameter.
    fn torch_adamw(p0: f64, gs: &[f64], lrs: &[f64], cfg: &OptimConfig) -> Vec<f64> {
        let (b1, b2) = cfg.betas;
        let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
        let mut out = vec![];
        for (t, (&g, &lr)) in gs.iter().zip(lrs).enumerate() {
            let t = (t + 1) as i32;
            p *= 1.0 - lr * cfg.weight_decay;
            m += (g - m) * (1.0 - b1);
            v = v * b2 + (1.0 - b2) * g * g;
            let denom = v.sqrt() / (1.0 - b2.powi(t)).sqrt() + cfg.eps;
            p -= lr / (1.0 - b1.powi(t)) * m / denom;
            out.push(p);
        }
        out
    }

    #[test]
    fn adamw_matches_the_pytorch_formula() {
        let cfg = OptimConfig::default();
        let p0 = [0.5f32, -1.25, 2.0];
        let gs = [[0.1f32, -0.3, 0.0], [0.2, 0.1, 1e-3], [-0.4, 0.05, 2.0]];
        let lrs = [1e-4, 5e-4, 1e-3];
        let x = var(&p0);
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], cfg.clone()).unwrap();
        for (g, lr) in gs.iter().zip(lrs) {
            opt.step(&grads_for(&x, g), lr).unwrap();
        }
        let got = x.as_tensor().to_vec1::<f32>().unwrap();
        for i in 0..3 {
            let gi: Vec<f64> = gs.iter().map(|g| g[i] as f64).collect();
            let want = *torch_adamw(p0[i] as f64, &gi, &lrs, &cfg).last().unwrap();
            assert!(
                (got[i] as f64 - want).abs() < 1e-6,
                "{i}: {} vs {want}",
                got[i]
            );
        }
        // hand value: one step from p=1, g=0.5, lr=0.1, wd=0.01:
        // p·(1−1e-3) = 0.999; m̂ = 0.5, v̂ = 0.25 → update 0.1·0.5/(0.5+1e-8) ≈ 0.1 → 0.899
        let y = var(&[1.0]);
        let mut o = AdamW::new(vec![("y".into(), y.clone())], cfg).unwrap();
        o.step(&grads_for(&y, &[0.5]), 0.1).unwrap();
        let got = y.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((got - 0.899).abs() < 1e-6, "{got}");
        assert_eq!(o.step_count(), 1);
    }

    #[test]
    fn parameters_without_a_gradient_are_left_alone() {
        let a = var(&[1.0]);
        let b = var(&[2.0]);
        let mut o = AdamW::new(
            vec![("a".into(), a.clone()), ("b".into(), b.clone())],
            OptimConfig::default(),
        )
        .unwrap();
        o.step(&grads_for(&a, &[1.0]), 1e-2).unwrap();
        assert_eq!(b.as_tensor().to_vec1::<f32>().unwrap(), [2.0]);
        assert_ne!(a.as_tensor().to_vec1::<f32>().unwrap(), [1.0]);
    }

    #[test]
    fn saved_state_gives_bit_identical_next_steps() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = OptimConfig::default();
        let p0 = [0.3f32, -0.7, 1.1, 0.0];
        let g = |s: usize| -> Vec<f32> { (0..4).map(|i| ((s * 7 + i * 3) as f32).sin()).collect() };
        let a = var(&p0);
        let mut oa = AdamW::new(vec![("w".into(), a.clone())], cfg.clone()).unwrap();
        for s in 0..3 {
            oa.step(&grads_for(&a, &g(s)), 1e-3).unwrap();
        }
        let path = dir.path().join("opt.safetensors");
        oa.save(&path).unwrap();
        // a second optimiser on a copy of the parameters, restored from disk
        let b = Var::from_tensor(&a.as_tensor().copy().unwrap()).unwrap();
        let mut ob = AdamW::new(vec![("w".into(), b.clone())], cfg.clone()).unwrap();
        ob.load(&path).unwrap();
        assert_eq!(ob.step_count(), 3);
        for s in 3..6 {
            oa.step(&grads_for(&a, &g(s)), 1e-3).unwrap();
            ob.step(&grads_for(&b, &g(s)), 1e-3).unwrap();
        }
        let (x, y) = (
            a.as_tensor().to_vec1::<f32>().unwrap(),
            b.as_tensor().to_vec1::<f32>().unwrap(),
        );
        assert_eq!(
            x.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            y.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
        // a state of another parameter set is refused with the key named
        let c = var(&[0.0; 3]);
        let mut oc = AdamW::new(vec![("w".into(), c)], cfg.clone()).unwrap();
        let e = oc.load(&path).unwrap_err().to_string();
        assert!(e.contains("adamw.m.w") && e.contains("[4]"), "{e}");
        let d = var(&[0.0; 4]);
        let mut od = AdamW::new(vec![("other".into(), d)], cfg).unwrap();
        let e = od.load(&path).unwrap_err().to_string();
        assert!(e.contains("missing `adamw.m.other`"), "{e}");
    }

    #[test]
    fn cosine_schedule_warmup_and_floor() {
        let s = CosineSchedule::new(&OptimConfig::default(), 100);
        assert_eq!(s.warmup, 5);
        let lr = 1e-4;
        assert!((s.lr_at(0) - lr / 5.0).abs() < 1e-18);
        assert!((s.lr_at(4) - lr).abs() < 1e-18);
        assert!((s.lr_at(5) - lr).abs() < 1e-18); // p = 0
                                                  // midpoint of the cosine: r + (1−r)/2
        let mid = 5 + 95 / 2;
        let p = (mid - 5) as f64 / 95.0;
        let want = lr * (0.01 + 0.99 * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()));
        assert!((s.lr_at(mid as u64) - want).abs() < 1e-18);
        assert!((s.lr_at(100) - lr * 0.01).abs() < 1e-18);
        assert!((s.lr_at(1000) - lr * 0.01).abs() < 1e-18); // past the end: the floor
        let mut prev = f64::INFINITY;
        for k in 5..=100 {
            let v = s.lr_at(k);
            assert!(v <= prev + 1e-20);
            prev = v;
        }
        // no warm-up
        let s0 = CosineSchedule {
            lr: 1.0,
            warmup: 0,
            total: 10,
            min_ratio: 0.0,
        };
        assert_eq!(s0.lr_at(0), 1.0);
        assert!(s0.lr_at(10).abs() < 1e-15);
    }

    #[test]
    fn clip_follows_clip_grad_norm() {
        let a = var(&[0.0, 0.0]);
        let b = var(&[0.0]);
        let vars = vec![("a".to_string(), a.clone()), ("b".to_string(), b.clone())];
        // loss = 3·a0 + 4·b0 → grads (3, 0), (4): norm 5
        let l = ((a.as_tensor().get(0).unwrap() * 3.0).unwrap()
            + (b.as_tensor().get(0).unwrap() * 4.0).unwrap())
        .unwrap();
        let mut g = l.backward().unwrap();
        let n = clip_grad_norm(&mut g, &vars, 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-12);
        let coef = 1.0 / (5.0 + 1e-6);
        let ga = g.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        let gb = g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        assert!((ga[0] as f64 - 3.0 * coef).abs() < 1e-6 && ga[1] == 0.0);
        assert!((gb[0] as f64 - 4.0 * coef).abs() < 1e-6);
        assert!((grad_norm(&g, &vars).unwrap() - 1.0).abs() < 1e-6);
        // below the limit: untouched
        let n2 = clip_grad_norm(&mut g, &vars, 10.0).unwrap();
        assert!((n2 - 1.0).abs() < 1e-6);
        assert_eq!(g.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap(), gb);
    }

    #[test]
    fn config_errors_name_the_key() {
        let c = OptimConfig {
            betas: (0.9, 1.0),
            ..OptimConfig::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("optim.betas"));
        let c = OptimConfig {
            grad_clip: Some(0.0),
            ..OptimConfig::default()
        };
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("optim.grad_clip"));
    }
}
