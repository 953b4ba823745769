//! FastWAM's Robust-WAM reference cases `robust_training_loss` and
//! `robust_ablation_no_temporal_pe` (`shared/fixtures/fastwam/`, README "Robust-WAM
//! training-objective fixtures"): the FastWAM fixture model plus the fixture's queries and head,
//! run through [`crate::robust::training_step`] and compared output by output (every loss term,
//! per-query cosines, the query outputs, the head's predictions, `pred_action`, every gradient
//! and the global gradient norm).

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};

use super::fixture::{compare, Comparison, FixtureCase};
use crate::robust::fixture::case_config;
use crate::robust::{self as rb, Ablation, Result, RobustError, RobustParams};
use crate::wam::{WamError, WorldActionModel};

/// The Robust-WAM cases.
pub const ROBUST_CASES: &[&str] = &["robust_training_loss", "robust_ablation_no_temporal_pe"];

fn bad(msg: String) -> RobustError {
    RobustError::Wam(WamError::Input(msg))
}

/// Run a Robust-WAM case on the CPU; `tol` is atol = rtol for every tensor.
pub fn run_case(dir: &Path, case: &str, tol: f64) -> Result<Vec<Comparison>> {
    run_case_on(dir, case, tol, &Device::Cpu)
}

/// [`run_case`] with the model, queries, head and case tensors on `device`.
pub fn run_case_on(dir: &Path, case: &str, tol: f64, device: &Device) -> Result<Vec<Comparison>> {
    if !ROBUST_CASES.contains(&case) {
        return Err(bad(format!(
            "unknown Robust-WAM case `{case}`; known: {ROBUST_CASES:?}"
        )));
    }
    let fx = FixtureCase::load_on(dir, case, device)?;
    let model = fx.model()?;
    let cfg = case_config(&fx.json)?;
    cfg.validate()?;
    let mut res = vec![];
    // the positions we derive must be the reference's
    let want: Vec<f64> = fx.json["robust_wam"]["query_rope_positions"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
        .unwrap_or_default();
    let ours = cfg.query_positions(model.action_horizon());
    let ours_f: Vec<f64> = ours.iter().map(|p| p.unwrap_or(0.0)).collect();
    if cfg.ablation != Ablation::NoTemporalPe && ours_f != want {
        return Err(bad(format!(
            "query positions {ours_f:?} differ from the reference's {want:?}"
        )));
    }
    let mut tensors = BTreeMap::new();
    for k in [rb::KEY_QUERIES, rb::KEY_HEAD_WEIGHT, rb::KEY_HEAD_BIAS] {
        tensors.insert(k.to_string(), fx.get(k)?.clone());
    }
    let params = RobustParams::from_tensors(&tensors, &cfg, model.action_width(), DType::F32)?;
    let (batch, draws) = fx.training_inputs()?;
    let targets = fx.get("input.targets")?;
    let step = rb::training_step(&model, &cfg, Some(&params), &batch, &draws, Some(targets))?;
    let mut push = |name: &str, t: &Tensor| -> Result<()> {
        res.push(compare(name, t, fx.get(name)?, tol)?);
        Ok(())
    };
    push("output.loss_total", &step.loss_total)?;
    for (n, key) in [
        ("video", "output.loss_video"),
        ("action", "output.loss_action"),
    ] {
        let t = step
            .streams
            .iter()
            .find(|(s, _)| *s == n)
            .map(|(_, t)| t.clone())
            .ok_or_else(|| bad(format!("the model returned no `{n}` loss")))?;
        push(key, &t)?;
    }
    push(
        "output.loss_align",
        step.loss_align.as_ref().expect("K > 0"),
    )?;
    push("output.cos_per_query", step.cos.as_ref().expect("K > 0"))?;
    push("output.pred_action", &step.pred_action)?;
    // the alignment head's prediction from the reference's query outputs (checks g alone)
    let h_ref = fx.get("intermediate.query_out")?;
    let a = params.align(h_ref, targets)?;
    push("intermediate.align_pred", &a.pred)?;
    let mut vars = model.trainable_vars();
    vars.extend(params.named_vars());
    let mut sq = 0f64;
    for (k, v) in &vars {
        let g = step
            .grads
            .get(v.as_tensor())
            .ok_or_else(|| bad(format!("no gradient reaches `{k}`")))?;
        sq += rb::scalar_f64(&g.sqr()?.sum_all()?)?;
        push(&format!("grad.{k}"), g)?;
    }
    let gn = Tensor::new(sq.sqrt() as f32, &Device::Cpu)?;
    push("output.grad_global_norm", &gn)?;
    Ok(res)
}
