//! The Robust-WAM method (Robust-WAM paper, Sec. 3.2–3.3): K = T_f × C learnable *semantic
//! foresight* query tokens placed in a WAM's action stream, a linear alignment head
//! g: d → d_z on their last-block outputs, and the cosine alignment loss to frozen DINOv3 CLS
//! targets of future frames:
//!
//! ```text
//! L = L_WAM + λ_align · (1/K) Σ_k (1 − cos(g(h̄_k), z*_k))
//! ```
//!
//! Index maps (all documented as 1-indexed in the paper, 0-indexed in code):
//! - query k = (j−1)·C + c for future frame j ∈ 1..T_f and camera c ∈ 1..C
//!   (0-indexed: `k0 = j0·C + c0`, row-major `[T_f, C]`), see [`RobustConfig::query_index`];
//! - query k takes the action stream's positional map at action step τ_j = min(j·Δ, L)
//!   (1-indexed), i.e. 0-indexed action-step position τ_j − 1, see [`RobustConfig::tau`] and
//!   [`RobustConfig::query_positions`]; the family maps that position to its own scheme
//!   (a 1-D RoPE at that index, or at index + 1 behind a state token);
//! - target z*_{j,c} is the teacher target of frame t + j·Δ of camera c (clamped at the
//!   episode's last frame, as the video sampler clamps), see [`RobustConfig::target_offsets`].
//!
//! The model family knows nothing of this module: the queries go in through
//! [`ExtraActionTokens`] and their outputs come back from the family's training step.
//!
//! Checkpoint keys: `robust_wam.queries [K, d]`, `robust_wam.align_head.weight [d_z, d]`,
//! `robust_wam.align_head.bias [d_z]`.

pub mod fixture;

use std::cell::RefCell;
use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var, D};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::wam::{ExtraActionTokens, WamError, WorldActionModel};

/// Checkpoint key of the query tokens `[K, d]`.
pub const KEY_QUERIES: &str = "robust_wam.queries";
/// Checkpoint key of the alignment head weight `[d_z, d]`.
pub const KEY_HEAD_WEIGHT: &str = "robust_wam.align_head.weight";
/// Checkpoint key of the alignment head bias `[d_z]`.
pub const KEY_HEAD_BIAS: &str = "robust_wam.align_head.bias";
/// `eps` of the cosine similarity (each norm is clamped to at least this, as
/// `torch.nn.functional.cosine_similarity` does).
pub const COSINE_EPS: f64 = 1e-8;

/// Errors of the Robust-WAM stage.
#[derive(Debug, thiserror::Error)]
pub enum RobustError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// The WAM family failed.
    #[error(transparent)]
    Wam(#[from] WamError),
    /// A config value is invalid (names the key).
    #[error("invalid robust config: `{key}`: {msg}")]
    Config {
        /// The config key.
        key: &'static str,
        /// What is wrong and how to fix it.
        msg: String,
    },
    /// A tensor does not have the shape the config implies (names the tensor).
    #[error("`{name}`: expected shape {expected:?}, got {got:?}")]
    Shape {
        /// Tensor / checkpoint key.
        name: String,
        /// The expected shape.
        expected: Vec<usize>,
        /// The shape found.
        got: Vec<usize>,
    },
    /// A checkpoint lacks a Robust-WAM tensor.
    #[error("missing tensor `{0}` (a Robust-WAM checkpoint stores the queries and the head)")]
    Missing(String),
}

/// Result with [`RobustError`].
pub type Result<T> = std::result::Result<T, RobustError>;

/// The paper's ablations (Table 5), one switch each.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Ablation {
    /// The full method.
    #[default]
    None,
    /// No queries and λ_align = 0: the plain WAM run, otherwise identical.
    Baseline,
    /// Queries without temporal positional encoding (identity rotation).
    NoTemporalPe,
    /// Every query's target is the current frame o_t (z*_{j,c} = target of frame t, camera c).
    CurrentFrameTarget,
}

fn default_lambda_align() -> f64 {
    0.1
}
fn default_d_z() -> usize {
    768
}
fn default_query_init_std() -> f64 {
    0.02
}

/// The Robust-WAM settings (the `robust:` section of a finetune config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobustConfig {
    /// T_f: number of future frames.
    pub t_f: usize,
    /// The cameras, in query order (c = 1..C); names as in the targets' manifest.
    pub cameras: Vec<String>,
    /// Δ: frame stride between future frames (in dataset frames = action steps).
    pub frame_stride: usize,
    /// d_z: teacher feature width (768 for DINOv3 ViT-B/16).
    #[serde(default = "default_d_z")]
    pub d_z: usize,
    /// λ_align (0.1 by default; forced to 0 by the baseline ablation).
    #[serde(default = "default_lambda_align")]
    pub lambda_align: f64,
    /// Which ablation to run.
    #[serde(default)]
    pub ablation: Ablation,
    /// Standard deviation of the queries' N(0, σ²) initialisation.
    #[serde(default = "default_query_init_std")]
    pub query_init_std: f64,
}

impl RobustConfig {
    /// C: number of cameras.
    pub fn num_cameras(&self) -> usize {
        self.cameras.len()
    }

    /// K = T_f × C, or 0 for the baseline ablation.
    pub fn num_queries(&self) -> usize {
        if self.ablation == Ablation::Baseline {
            0
        } else {
            self.t_f * self.cameras.len()
        }
    }

    /// λ_align in effect (0 for the baseline).
    pub fn effective_lambda(&self) -> f64 {
        if self.ablation == Ablation::Baseline {
            0.0
        } else {
            self.lambda_align
        }
    }

    /// Check the config on its own (cross-checks with data and model live in the trainer).
    pub fn validate(&self) -> Result<()> {
        let bad = |key, msg: String| Err(RobustError::Config { key, msg });
        if self.t_f == 0 {
            return bad("robust.t_f", "must be ≥ 1 (number of future frames)".into());
        }
        if self.cameras.is_empty() {
            return bad(
                "robust.cameras",
                "list at least one camera (the targets' camera keys)".into(),
            );
        }
        let mut seen = std::collections::BTreeSet::new();
        for c in &self.cameras {
            if !seen.insert(c) {
                return bad("robust.cameras", format!("camera `{c}` is listed twice"));
            }
        }
        if self.frame_stride == 0 {
            return bad("robust.frame_stride", "must be ≥ 1 (Δ, in frames)".into());
        }
        if self.d_z == 0 {
            return bad("robust.d_z", "must be ≥ 1 (teacher feature width)".into());
        }
        if !(self.lambda_align.is_finite() && self.lambda_align >= 0.0) {
            return bad(
                "robust.lambda_align",
                format!("must be a finite number ≥ 0, got {}", self.lambda_align),
            );
        }
        if !(self.query_init_std.is_finite() && self.query_init_std >= 0.0) {
            return bad(
                "robust.query_init_std",
                format!("must be finite and ≥ 0, got {}", self.query_init_std),
            );
        }
        Ok(())
    }

    /// τ_j = min(j·Δ, L) for the 1-indexed future frame `j` (1-indexed action step).
    pub fn tau(&self, j: usize, horizon: usize) -> usize {
        (j * self.frame_stride).min(horizon)
    }

    /// 0-indexed query index of (1-indexed) future frame `j` and camera `c`: (j−1)·C + (c−1).
    pub fn query_index(&self, j: usize, c: usize) -> usize {
        (j - 1) * self.num_cameras() + (c - 1)
    }

    /// The (1-indexed) future frame j and camera c of the 0-indexed query `k`.
    pub fn frame_camera(&self, k: usize) -> (usize, usize) {
        let c = self.num_cameras();
        (k / c + 1, k % c + 1)
    }

    /// The action-step position (0-indexed: τ_j − 1) of every query, `None` (identity
    /// rotation) for the no-temporal-PE ablation. Length K.
    pub fn query_positions(&self, horizon: usize) -> Vec<Option<f64>> {
        (0..self.num_queries())
            .map(|k| {
                if self.ablation == Ablation::NoTemporalPe {
                    None
                } else {
                    let (j, _) = self.frame_camera(k);
                    Some((self.tau(j, horizon) - 1) as f64)
                }
            })
            .collect()
    }

    /// Frame offset from t of each future frame's target, j = 1..T_f: j·Δ (0 for the
    /// current-frame-target ablation). The caller clamps t + offset at the episode's last frame.
    pub fn target_offsets(&self) -> Vec<usize> {
        (1..=self.t_f)
            .map(|j| {
                if self.ablation == Ablation::CurrentFrameTarget {
                    0
                } else {
                    j * self.frame_stride
                }
            })
            .collect()
    }
}

/// The Robust-WAM parameters: queries and alignment head.
#[derive(Debug, Clone)]
pub struct RobustParams {
    /// `[K, d]` query tokens.
    pub queries: Var,
    /// `[d_z, d]` head weight.
    pub head_weight: Var,
    /// `[d_z]` head bias.
    pub head_bias: Var,
}

/// The alignment loss and its per-query cosines.
#[derive(Debug, Clone)]
pub struct AlignOutput {
    /// Scalar L_align (not λ-weighted).
    pub loss: Tensor,
    /// `[B, K]` cos(g(h̄_k), z*_k).
    pub cos: Tensor,
    /// `[B, K, d_z]` g(h̄_k).
    pub pred: Tensor,
}

impl RobustParams {
    /// Seeded initialisation from a `StdRng(seed)`, drawn in this order:
    /// queries `N(0, query_init_std²)` (Box–Muller on the RNG's uniforms), then the head as
    /// PyTorch's `nn.Linear` default does: weight and bias `U(−1/√d, 1/√d)`. The values are
    /// drawn in f32 and stored in `dtype`, the model's compute dtype (rounded for bf16; the
    /// optimiser keeps the f32 master).
    pub fn init(
        cfg: &RobustConfig,
        d: usize,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<Self> {
        let k = cfg.num_queries();
        let mut rng = StdRng::seed_from_u64(seed);
        let std = cfg.query_init_std as f32;
        let q: Vec<f32> = (0..k * d)
            .map(|_| std * standard_normal(&mut rng))
            .collect();
        let bound = 1.0 / (d as f32).sqrt();
        let w: Vec<f32> = (0..cfg.d_z * d)
            .map(|_| rng.gen_range(-bound..bound))
            .collect();
        let b: Vec<f32> = (0..cfg.d_z).map(|_| rng.gen_range(-bound..bound)).collect();
        let var = |t: Tensor| -> Result<Var> { Ok(Var::from_tensor(&t.to_dtype(dtype)?)?) };
        Ok(Self {
            queries: var(Tensor::from_vec(q, (k, d), device)?)?,
            head_weight: var(Tensor::from_vec(w, (cfg.d_z, d), device)?)?,
            head_bias: var(Tensor::from_vec(b, cfg.d_z, device)?)?,
        })
    }

    /// From checkpoint tensors (keys [`KEY_QUERIES`], [`KEY_HEAD_WEIGHT`], [`KEY_HEAD_BIAS`]),
    /// checked against `K = cfg.num_queries()`, `d` and `d_z`; cast to `dtype`.
    pub fn from_tensors(
        tensors: &BTreeMap<String, Tensor>,
        cfg: &RobustConfig,
        d: usize,
        dtype: DType,
    ) -> Result<Self> {
        let get = |key: &str, shape: Vec<usize>| -> Result<Var> {
            let t = tensors
                .get(key)
                .ok_or_else(|| RobustError::Missing(key.into()))?;
            if t.dims() != shape.as_slice() {
                return Err(RobustError::Shape {
                    name: key.into(),
                    expected: shape,
                    got: t.dims().to_vec(),
                });
            }
            Ok(Var::from_tensor(&t.to_dtype(dtype)?)?)
        };
        Ok(Self {
            queries: get(KEY_QUERIES, vec![cfg.num_queries(), d])?,
            head_weight: get(KEY_HEAD_WEIGHT, vec![cfg.d_z, d])?,
            head_bias: get(KEY_HEAD_BIAS, vec![cfg.d_z])?,
        })
    }

    /// The tensors under their checkpoint keys.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        vec![
            (KEY_QUERIES.into(), self.queries.clone()),
            (KEY_HEAD_WEIGHT.into(), self.head_weight.clone()),
            (KEY_HEAD_BIAS.into(), self.head_bias.clone()),
        ]
    }

    /// K.
    pub fn num_queries(&self) -> usize {
        self.queries.dims()[0]
    }

    /// The queries as extra action-stream tokens `[1, K, d]` at the config's positions.
    pub fn extra_tokens(&self, cfg: &RobustConfig, horizon: usize) -> Result<ExtraActionTokens> {
        let positions = cfg.query_positions(horizon);
        if positions.len() != self.num_queries() {
            return Err(RobustError::Shape {
                name: KEY_QUERIES.into(),
                expected: vec![positions.len(), self.queries.dims()[1]],
                got: self.queries.dims().to_vec(),
            });
        }
        Ok(ExtraActionTokens {
            tokens: self.queries.as_tensor().unsqueeze(0)?, // [1, K, d]
            positions,
        })
    }

    /// g(h̄) and the alignment loss. The head runs in the parameters' dtype (bf16 compute under
    /// mixed precision, like an autocast `nn.Linear`); the cosine and the mean are reduced in f32
    /// (at least), so `loss` and `cos` are f32 (f64 when the parameters are f64).
    ///
    /// # Shapes
    /// - `hidden`: `[B, K, d]` raw last-block query outputs
    /// - `targets`: `[B, K, d_z]` z*
    /// - returns loss `[]`, cos `[B, K]`, pred `[B, K, d_z]`
    pub fn align(&self, hidden: &Tensor, targets: &Tensor) -> candle_core::Result<AlignOutput> {
        let w = self.head_weight.as_tensor();
        let pred = hidden
            .to_dtype(w.dtype())?
            .broadcast_matmul(&w.t()?)? // [B, K, d_z]
            .broadcast_add(self.head_bias.as_tensor())?;
        let red = match w.dtype() {
            DType::F64 => DType::F64,
            _ => DType::F32,
        };
        let cos = cosine(&pred.to_dtype(red)?, &targets.to_dtype(red)?)?; // [B, K]
        let loss = (cos.ones_like()? - &cos)?.mean_all()?;
        Ok(AlignOutput { loss, cos, pred })
    }
}

/// One N(0, 1) draw by Box–Muller from two of the RNG's uniforms (u1 in (0, 1]).
fn standard_normal(rng: &mut StdRng) -> f32 {
    let u1: f64 = 1.0 - rng.gen::<f64>();
    let u2: f64 = rng.gen::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// `torch.nn.functional.cosine_similarity(a, b, dim=-1, eps=1e-8)`: each norm clamped to
/// ≥ eps, differentiable.
///
/// # Shapes
/// `a`, `b`: `[.., n]` → `[..]`.
pub fn cosine(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    let dot = (a * b)?.sum(D::Minus1)?;
    let na = a.sqr()?.sum(D::Minus1)?.sqrt()?.maximum(COSINE_EPS)?;
    let nb = b.sqr()?.sum(D::Minus1)?.sqrt()?.maximum(COSINE_EPS)?;
    dot / (na * nb)?
}

/// One Robust-WAM training step's results (all detached).
#[derive(Debug)]
pub struct RobustStep {
    /// Scalar `L_WAM + λ_align·L_align`.
    pub loss_total: Tensor,
    /// The family's λ-weighted stream losses (`video`, `action`, …).
    pub streams: Vec<(&'static str, Tensor)>,
    /// Scalar L_align (unweighted); None for the baseline.
    pub loss_align: Option<Tensor>,
    /// `[B, K]` per-query cosines; None for the baseline.
    pub cos: Option<Tensor>,
    /// `[B, L, a]` predicted action velocity.
    pub pred_action: Tensor,
    /// Gradients of every model var and every Robust-WAM var (none for the baseline's).
    pub grads: GradStore,
}

impl RobustStep {
    /// The named stream loss as f64.
    pub fn stream_f64(&self, name: &str) -> Option<f64> {
        self.streams
            .iter()
            .find(|(n, _)| *n == name)
            .and_then(|(_, t)| scalar_f64(t).ok())
    }
}

/// A scalar tensor as f64.
pub fn scalar_f64(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// A Robust-WAM training step (forward + backward) through the family's
/// [`WorldActionModel::training_step`] (which may use gradient checkpointing).
///
/// `targets` is `[B, K, d_z]` (ignored for the baseline, which runs the plain WAM step with no
/// extra tokens and no alignment loss).
pub fn training_step<M: WorldActionModel + ?Sized>(
    model: &M,
    cfg: &RobustConfig,
    params: Option<&RobustParams>,
    batch: &M::Batch,
    draws: &M::Draws,
    targets: Option<&Tensor>,
) -> Result<RobustStep> {
    let detach_streams = |s: &[crate::wam::StreamLoss]| {
        s.iter()
            .map(|s| (s.name, s.value.detach()))
            .collect::<Vec<_>>()
    };
    if cfg.num_queries() == 0 {
        let s = model.training_step(batch, draws, None, &[], None)?;
        return Ok(RobustStep {
            loss_total: s.loss,
            streams: detach_streams(&s.streams),
            loss_align: None,
            cos: None,
            pred_action: s.pred_action,
            grads: s.grads,
        });
    }
    let params = params.ok_or(RobustError::Config {
        key: "robust",
        msg: "the method needs queries and an alignment head (none were given)".into(),
    })?;
    let targets = targets.ok_or(RobustError::Config {
        key: "robust",
        msg: "the alignment loss needs targets z* [B, K, d_z] (none were given)".into(),
    })?;
    let extra = params.extra_tokens(cfg, model.action_horizon())?;
    let lambda = cfg.effective_lambda();
    let stash: RefCell<Option<(Tensor, Tensor)>> = RefCell::new(None);
    let align_loss = |h: &Tensor| -> candle_core::Result<Tensor> {
        let a = params.align(h, targets)?;
        *stash.borrow_mut() = Some((a.loss.detach(), a.cos.detach()));
        a.loss * lambda
    };
    let vars: Vec<Var> = params.named_vars().into_iter().map(|(_, v)| v).collect();
    let s = model.training_step(batch, draws, Some(&extra), &vars, Some(&align_loss))?;
    let (loss_align, cos) = stash.into_inner().ok_or(RobustError::Config {
        key: "robust",
        msg: "the model's training step did not evaluate the alignment loss".into(),
    })?;
    Ok(RobustStep {
        loss_total: s.loss,
        streams: detach_streams(&s.streams),
        loss_align: Some(loss_align),
        cos: Some(cos),
        pred_action: s.pred_action,
        grads: s.grads,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(t_f: usize, c: usize, delta: usize) -> RobustConfig {
        RobustConfig {
            t_f,
            cameras: (0..c).map(|i| format!("cam{i}")).collect(),
            frame_stride: delta,
            d_z: 4,
            lambda_align: 0.1,
            ablation: Ablation::None,
            query_init_std: 0.02,
        }
    }

    #[test]
    fn tau_clamps_at_the_horizon() {
        let c = cfg(4, 2, 2);
        assert_eq!(
            (1..=4).map(|j| c.tau(j, 8)).collect::<Vec<_>>(),
            [2, 4, 6, 8]
        );
        // T_f·Δ > L: the last frames clamp to L
        let c = cfg(4, 1, 3);
        assert_eq!(
            (1..=4).map(|j| c.tau(j, 8)).collect::<Vec<_>>(),
            [3, 6, 8, 8]
        );
        assert_eq!(
            c.query_positions(8),
            vec![Some(2.0), Some(5.0), Some(7.0), Some(7.0)]
        );
        let c = cfg(2, 3, 16);
        assert_eq!(
            c.query_positions(32),
            vec![Some(15.0); 3]
                .into_iter()
                .chain(vec![Some(31.0); 3])
                .collect::<Vec<_>>()
        );
        let c = cfg(3, 1, 10);
        assert_eq!(c.query_positions(4), vec![Some(3.0), Some(3.0), Some(3.0)]);
    }

    #[test]
    fn fixture_positions() {
        let c = cfg(4, 2, 2);
        let p: Vec<f64> = c
            .query_positions(8)
            .into_iter()
            .map(|p| p.unwrap())
            .collect();
        assert_eq!(p, [1.0, 1.0, 3.0, 3.0, 5.0, 5.0, 7.0, 7.0]);
        let mut n = c.clone();
        n.ablation = Ablation::NoTemporalPe;
        assert_eq!(n.query_positions(8), vec![None; 8]);
    }

    #[test]
    fn query_index_is_row_major_frame_then_camera() {
        let c = cfg(4, 3, 1);
        let mut k = 0;
        for j in 1..=4 {
            for cam in 1..=3 {
                assert_eq!(c.query_index(j, cam), k);
                assert_eq!(c.frame_camera(k), (j, cam));
                k += 1;
            }
        }
        assert_eq!(c.num_queries(), 12);
    }

    #[test]
    fn ablations_switch_one_thing_each() {
        let mut c = cfg(4, 2, 2);
        assert_eq!(c.target_offsets(), [2, 4, 6, 8]);
        c.ablation = Ablation::CurrentFrameTarget;
        assert_eq!(c.target_offsets(), [0, 0, 0, 0]);
        assert_eq!(c.num_queries(), 8);
        assert_eq!(c.query_positions(8)[7], Some(7.0));
        c.ablation = Ablation::Baseline;
        assert_eq!(c.num_queries(), 0);
        assert_eq!(c.effective_lambda(), 0.0);
        assert!(c.query_positions(8).is_empty());
    }

    #[test]
    fn validate_names_the_key() {
        let mut c = cfg(4, 2, 2);
        assert!(c.validate().is_ok());
        c.frame_stride = 0;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("robust.frame_stride"));
        let mut c = cfg(4, 2, 2);
        c.cameras = vec!["a".into(), "a".into()];
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("listed twice"));
        let mut c = cfg(4, 2, 2);
        c.lambda_align = f64::NAN;
        assert!(c
            .validate()
            .unwrap_err()
            .to_string()
            .contains("robust.lambda_align"));
    }

    #[test]
    fn align_loss_on_known_vectors() {
        let dev = Device::Cpu;
        let c = cfg(1, 2, 1);
        // head = identity (d = d_z = 2), zero bias
        let p = RobustParams {
            queries: Var::zeros((2, 2), DType::F64, &dev).unwrap(),
            head_weight: Var::from_tensor(&Tensor::new(&[[1f64, 0.], [0., 1.]], &dev).unwrap())
                .unwrap(),
            head_bias: Var::zeros(2, DType::F64, &dev).unwrap(),
        };
        let _ = c;
        let h = Tensor::new(&[[[1f64, 0.], [1., 1.]]], &dev).unwrap(); // [1, 2, 2]
        let z = Tensor::new(&[[[2f64, 0.], [-1., -1.]]], &dev).unwrap();
        let a = p.align(&h, &z).unwrap();
        let cos = a.cos.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        assert!((cos[0] - 1.0).abs() < 1e-12 && (cos[1] + 1.0).abs() < 1e-12);
        // (1 − 1 + 1 + 1) / 2 = 1
        assert!((scalar_f64(&a.loss).unwrap() - 1.0).abs() < 1e-12);
        // a zero vector: norm clamped at eps → cos 0, no NaN
        let z0 = Tensor::zeros((1, 2, 2), DType::F64, &dev).unwrap();
        let a0 = p.align(&h, &z0).unwrap();
        assert_eq!(scalar_f64(&a0.loss).unwrap(), 1.0);
    }

    #[test]
    fn init_is_seeded_and_shaped() {
        let dev = Device::Cpu;
        let c = cfg(4, 2, 2);
        let a = RobustParams::init(&c, 6, 7, &dev, DType::F32).unwrap();
        let b = RobustParams::init(&c, 6, 7, &dev, DType::F32).unwrap();
        let d = RobustParams::init(&c, 6, 8, &dev, DType::F32).unwrap();
        assert_eq!(a.queries.dims(), [8, 6]);
        assert_eq!(a.head_weight.dims(), [4, 6]);
        assert_eq!(a.head_bias.dims(), [4]);
        let v = |p: &RobustParams| p.queries.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v(&a), v(&b));
        assert_ne!(v(&a), v(&d));
        let bound = 1.0 / 6f32.sqrt();
        let w = a
            .head_weight
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(w.iter().all(|x| x.abs() <= bound));
        let q = v(&a);
        let std = (q.iter().map(|x| x * x).sum::<f32>() / q.len() as f32).sqrt();
        assert!(std > 0.005 && std < 0.05, "std {std}");
    }

    #[test]
    fn from_tensors_checks_shapes() {
        let dev = Device::Cpu;
        let c = cfg(4, 2, 2);
        let p = RobustParams::init(&c, 6, 7, &dev, DType::F32).unwrap();
        let mut m: BTreeMap<String, Tensor> = p
            .named_vars()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().clone()))
            .collect();
        assert!(RobustParams::from_tensors(&m, &c, 6, DType::F32).is_ok());
        let e = RobustParams::from_tensors(&m, &c, 5, DType::F32)
            .unwrap_err()
            .to_string();
        assert!(e.contains(KEY_QUERIES) && e.contains("[8, 5]"), "{e}");
        m.remove(KEY_HEAD_BIAS);
        let e = RobustParams::from_tensors(&m, &c, 6, DType::F32)
            .unwrap_err()
            .to_string();
        assert!(e.contains(KEY_HEAD_BIAS), "{e}");
    }
}
