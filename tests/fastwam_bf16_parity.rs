//! bf16 step parity with the FastWAM reference: our `model.dtype: bf16` training step (bf16
//! weights and compute, losses reduced in f32, bf16 gradients) on the tiny fixture model against
//! the reference's own bf16 step (`training_loss_bf16.*`, written by
//! `scripts/gen_bf16_training_loss.py`: the model in torch.bfloat16 under bf16 autocast, as its
//! trainer runs `mixed_precision: bf16`), same weights, inputs and draws as `training_loss.*`.
//!
//! Two bf16 implementations round at different places, so they cannot agree to f32 precision.
//! The tolerance is stated relative to the reference's own bf16-vs-f32 gap G (recorded in the
//! fixture JSON): each of our numbers must be within `KAPPA · G` of the reference's bf16 number
//! (the loss, the global relative L2 error of all gradients, and each parameter's relative L2
//! error against the larger of its own G and the global G). Two independent bf16 roundings of
//! the same f32 computation are each about G from it, so about √2·G from each other; KAPPA = 2
//! leaves room for that and nothing like a wrong formula (which shows as O(1) relative errors
//! across the board, or a loss off by far more than G).

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use robust_wam::wam::fastwam::checkpoint::read_checkpoint;
use robust_wam::wam::fastwam::FastWam;
use robust_wam::wam::WorldActionModel;

const KAPPA: f64 = 2.0;

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

/// (Σ (a − b)², Σ b²).
fn sq(a: &Tensor, b: &Tensor) -> (f64, f64) {
    let (a, b) = (f64s(a), f64s(b));
    assert_eq!(a.len(), b.len());
    let d = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
    let n = b.iter().map(|y| y * y).sum();
    (d, n)
}

fn scalar(t: &Tensor) -> f64 {
    f64s(t)[0]
}

#[test]
fn bf16_step_matches_the_reference_bf16_step_within_its_own_bf16_gap() {
    let fx = common::fastwam_case("training_loss");
    let refb: HashMap<String, Tensor> = candle_core::safetensors::load(
        common::fixture("fastwam", "training_loss_bf16.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(common::fixture("fastwam", "training_loss_bf16.json")).unwrap(),
    )
    .unwrap();
    let gap = &meta["reference_bf16_vs_f32_gap"];
    let g_global = gap["grad_rel_l2_global"].as_f64().unwrap();
    let g_loss = gap["loss_abs"]["loss_total"].as_f64().unwrap();

    let ck = read_checkpoint(&common::fixture("fastwam", "fastwam_weights.safetensors")).unwrap();
    let model = FastWam::from_tensors(
        fx.dit_config().unwrap(),
        ck.tensors,
        "w",
        &Device::Cpu,
        DType::BF16,
    )
    .unwrap();
    let (batch, draws) = fx.training_inputs().unwrap();
    let s = model
        .training_step(&batch, &draws, None, &[], None)
        .unwrap();
    assert_eq!(s.loss.dtype(), DType::F32, "the loss is reduced in f32");

    // the loss
    let ours = scalar(&s.loss);
    let theirs = scalar(&refb["output.loss_total"]);
    let f32_ref = scalar(fx.get("output.loss_total").unwrap());
    let dl = (ours - theirs).abs();
    eprintln!(
        "loss: ours bf16 {ours:.6}, reference bf16 {theirs:.6}, reference f32 {f32_ref:.6}; \
         |ours − ref bf16| {dl:.3e} vs the reference's bf16 gap {g_loss:.3e}"
    );
    assert!(
        dl <= KAPPA * g_loss,
        "loss off by {dl:e} > {KAPPA}·{g_loss:e}"
    );

    // the gradients
    let (mut d_all, mut n_all, mut d32_all) = (0.0, 0.0, 0.0);
    let mut worst = (String::new(), 0.0f64, 0.0f64);
    let vars = model.trainable_vars();
    assert_eq!(vars.len(), 139);
    for (k, v) in &vars {
        let g = s
            .grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{k}: no grad"));
        assert_eq!(g.dtype(), DType::BF16, "{k}");
        let key = format!("grad.{k}");
        let rb = &refb[&key];
        let r32 = fx.get(&key).unwrap();
        let (d, n) = sq(g, rb);
        let (d32, _) = sq(g, r32);
        d_all += d;
        n_all += n;
        d32_all += d32;
        let rel = (d / n.max(1e-300)).sqrt();
        let own = gap["per_param"][&key]["rel_l2"].as_f64().unwrap();
        let bound = KAPPA * own.max(g_global);
        if worst.0.is_empty() || rel / bound > worst.1 / worst.2 {
            worst = (k.clone(), rel, bound);
        }
        assert!(
            rel <= bound,
            "{k}: rel L2 vs the reference bf16 {rel:.3e} > {KAPPA}·max(own gap {own:.3e}, global {g_global:.3e})"
        );
    }
    let rel_all = (d_all / n_all).sqrt();
    let n32: f64 = vars
        .iter()
        .map(|(k, _)| {
            sq(
                fx.get(&format!("grad.{k}")).unwrap(),
                fx.get(&format!("grad.{k}")).unwrap(),
            )
            .1
        })
        .sum();
    let rel32 = (d32_all / n32).sqrt();
    eprintln!(
        "grads: rel L2 (all) ours bf16 vs reference bf16 {rel_all:.3e}, ours bf16 vs reference f32 \
         {rel32:.3e}; the reference's own bf16 vs f32 {g_global:.3e}; tightest parameter {} \
         ({:.3e} of bound {:.3e})",
        worst.0, worst.1, worst.2
    );
    assert!(
        rel_all <= KAPPA * g_global,
        "{rel_all:e} > {KAPPA}·{g_global:e}"
    );
    // and our bf16 is about as far from f32 as the reference's bf16 is (a bf16 step, not an f32 one)
    assert!(rel32 <= KAPPA * g_global, "{rel32:e}");
    assert!(rel32 > 0.0);
}
