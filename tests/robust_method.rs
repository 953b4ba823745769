//! The Robust-WAM step on the tiny FastWAM fixture model beyond the reference cases: the
//! baseline ablation is exactly the plain WAM loss, the τ clamp (T_f·Δ > L) and other
//! T_f / C / Δ run through the model with a gradient on every parameter (queries and head
//! included), and the current-frame ablation changes only which targets are used.

mod common;

use candle_core::{DType, Tensor};
use robust_wam::robust::fixture::case_config;
use robust_wam::robust::{training_step, Ablation, RobustParams};
use robust_wam::wam::fastwam::fixture::FixtureCase;
use robust_wam::wam::WorldActionModel;

fn fixture(case: &str) -> FixtureCase {
    common::fastwam_case(case)
}

fn f(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

#[test]
fn baseline_is_exactly_the_plain_wam_loss() {
    let fx = fixture("training_loss");
    let model = fx.model().unwrap();
    let mut cfg = case_config(&fixture("robust_training_loss").json).unwrap();
    cfg.ablation = Ablation::Baseline;
    let (batch, draws) = fx.training_inputs().unwrap();
    let s = training_step(&model, &cfg, None, &batch, &draws, None).unwrap();
    let plain = model.training_forward(&batch, &draws, None).unwrap();
    assert_eq!(f(&s.loss_total).to_bits(), f(&plain.loss).to_bits());
    assert!(s.loss_align.is_none() && s.cos.is_none());
    let want = f(fx.get("output.loss_total").unwrap());
    assert!((f(&s.loss_total) - want).abs() <= 1e-5 * want.abs());
}

#[test]
fn clamped_and_other_layouts_reach_every_parameter() {
    let fx = fixture("robust_training_loss");
    let model = fx.model().unwrap();
    let (batch, draws) = fx.training_inputs().unwrap();
    let l = model.action_horizon(); // 8
    let b = batch.action.dim(0).unwrap();
    // (T_f, C, Δ): the clamp case 4 × 3 > 8, a single camera, Δ > L, three cameras
    for (t_f, c, delta) in [(4usize, 1usize, 3usize), (3, 2, 10), (2, 3, 4)] {
        let mut cfg = case_config(&fx.json).unwrap();
        cfg.t_f = t_f;
        cfg.cameras = (0..c).map(|i| format!("cam{i}")).collect();
        cfg.frame_stride = delta;
        let k = cfg.num_queries();
        let pos = cfg.query_positions(l);
        assert!(pos.iter().all(|p| p.unwrap() <= (l - 1) as f64));
        assert_eq!(pos[k - 1], Some(((t_f * delta).min(l) - 1) as f64));
        let p =
            RobustParams::init(&cfg, model.action_width(), 3, model.device(), DType::F32).unwrap();
        let z = Tensor::ones((b, k, cfg.d_z), DType::F32, model.device()).unwrap();
        let s = training_step(&model, &cfg, Some(&p), &batch, &draws, Some(&z)).unwrap();
        assert_eq!(s.cos.as_ref().unwrap().dims(), [b, k]);
        let total = f(&s.loss_total);
        let parts = s.stream_f64("video").unwrap()
            + s.stream_f64("action").unwrap()
            + 0.1 * f(s.loss_align.as_ref().unwrap());
        assert!((total - parts).abs() < 1e-5, "{total} vs {parts}");
        let mut vars = model.trainable_vars();
        vars.extend(p.named_vars());
        for (name, v) in &vars {
            let g = s
                .grads
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("({t_f},{c},{delta}): no gradient for {name}"));
            let n = f(&g.abs().unwrap().sum_all().unwrap());
            // the video expert's last head does not depend on the action stream, but every
            // parameter still gets its own-stream gradient
            assert!(n > 0.0, "({t_f},{c},{delta}): zero gradient for {name}");
        }
    }
}

#[test]
fn no_temporal_pe_moves_only_the_query_positions() {
    let fx = fixture("robust_training_loss");
    let model = fx.model().unwrap();
    let (batch, draws) = fx.training_inputs().unwrap();
    let cfg = case_config(&fx.json).unwrap();
    let mut nope = cfg.clone();
    nope.ablation = Ablation::NoTemporalPe;
    let p = RobustParams::init(&cfg, model.action_width(), 3, model.device(), DType::F32).unwrap();
    let z = fx.get("input.targets").unwrap();
    let a = training_step(&model, &cfg, Some(&p), &batch, &draws, Some(z)).unwrap();
    let n = training_step(&model, &nope, Some(&p), &batch, &draws, Some(z)).unwrap();
    assert_eq!(a.stream_f64("video"), n.stream_f64("video"));
    assert_ne!(
        f(a.loss_align.as_ref().unwrap()),
        f(n.loss_align.as_ref().unwrap())
    );
}
