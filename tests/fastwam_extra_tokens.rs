//! The extra-action-token path of the WAM abstraction, checked against the reference's
//! Robust-WAM objective fixtures (`robust_training_loss`, `robust_ablation_no_temporal_pe`):
//! the fixture's `robust_wam.queries` go through `ExtraActionTokens` (a `Var`), the alignment head
//! and cosine loss are computed here in the test (they belong to the Robust-WAM stage), and we
//! compare `intermediate.query_out`, the stream losses, `pred_action`, the total loss, the gradient
//! w.r.t. the queries and every base-parameter gradient.

mod common;

use candle_core::{DType, Tensor, Var, D};
use common::fastwam_case;
use robust_wam::wam::fastwam::fixture::{compare, Comparison};
use robust_wam::wam::{ExtraActionTokens, WorldActionModel};

const TOL: f64 = 1e-4;

fn run(case: &str, temporal_pe: bool) -> Vec<Comparison> {
    let fx = fastwam_case(case);
    let model = fx.load_model_checked();
    let rw = &fx.json["robust_wam"];
    let positions: Vec<Option<f64>> = if temporal_pe {
        rw["query_rope_positions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| Some(p.as_f64().unwrap()))
            .collect()
    } else {
        vec![None; rw["K"].as_u64().unwrap() as usize]
    };
    let queries = Var::from_tensor(fx.get("robust_wam.queries").unwrap()).unwrap();
    let gw = Var::from_tensor(fx.get("robust_wam.align_head.weight").unwrap()).unwrap();
    let gb = Var::from_tensor(fx.get("robust_wam.align_head.bias").unwrap()).unwrap();
    let extra = ExtraActionTokens {
        tokens: queries.as_tensor().unsqueeze(0).unwrap(), // [1, K, Da]
        positions,
    };
    let (batch, draws) = fx.training_inputs().unwrap();
    let out = model
        .training_forward(&batch, &draws, Some(&extra))
        .unwrap();
    let h = out.extra_hidden.clone().unwrap(); // [B, K, Da]
                                               // alignment head + cosine loss (test-side stand-in for the Robust-WAM stage)
    let pred = h
        .broadcast_matmul(&gw.as_tensor().t().unwrap())
        .unwrap()
        .broadcast_add(gb.as_tensor())
        .unwrap(); // [B, K, d_z]
    let z = fx.get("input.targets").unwrap();
    let eps = 1e-8f64;
    let dot = (&pred * z).unwrap().sum(D::Minus1).unwrap();
    let np = pred
        .sqr()
        .unwrap()
        .sum(D::Minus1)
        .unwrap()
        .sqrt()
        .unwrap()
        .maximum(eps)
        .unwrap();
    let nz = z
        .sqr()
        .unwrap()
        .sum(D::Minus1)
        .unwrap()
        .sqrt()
        .unwrap()
        .maximum(eps)
        .unwrap();
    let cos = (dot / (np * nz).unwrap()).unwrap(); // [B, K]
    let loss_align = (cos.ones_like().unwrap() - &cos)
        .unwrap()
        .mean_all()
        .unwrap();
    let lambda = rw["lambda_align"].as_f64().unwrap();
    let total = (&out.loss + (&loss_align * lambda).unwrap()).unwrap();
    let grads = total.backward().unwrap();

    // Every compared tensor is the fixture's tensor of the same name.
    let cmp = |name: &str, ours: &Tensor| compare(name, ours, fx.get(name).unwrap(), TOL).unwrap();
    let mut res = vec![
        cmp("intermediate.query_out", &h),
        cmp("output.loss_video", out.stream("video").unwrap()),
        cmp("output.loss_action", out.stream("action").unwrap()),
        cmp("output.pred_action", &out.pred_action),
        cmp("output.cos_per_query", &cos),
        cmp("output.loss_total", &total),
    ];
    let gq = grads
        .get(queries.as_tensor())
        .expect("gradient reaches the queries");
    res.push(cmp("grad.robust_wam.queries", gq));
    for (k, var) in model.trainable_vars() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {k}"));
        res.push(cmp(&format!("grad.{k}"), g));
    }
    res
}

fn assert_all(case: &str, res: &[Comparison]) {
    let bad: Vec<String> = res
        .iter()
        .filter(|c| !c.pass)
        .map(|c| format!("{} abs {:.3e} rel {:.3e}", c.name, c.max_abs, c.max_rel))
        .collect();
    let worst = res.iter().map(|c| c.max_abs).fold(0f64, f64::max);
    eprintln!("{case}: {} tensors, worst abs {worst:.3e}", res.len());
    assert!(bad.is_empty(), "{case}:\n{}", bad.join("\n"));
    assert_eq!(
        res.iter().filter(|c| c.name.starts_with("grad.")).count(),
        140
    );
}

#[test]
fn queries_with_temporal_rope_match_robust_fixture() {
    let res = run("robust_training_loss", true);
    assert_all("robust_training_loss", &res);
}

#[test]
fn queries_without_positions_match_ablation_fixture() {
    let res = run("robust_ablation_no_temporal_pe", false);
    assert_all("robust_ablation_no_temporal_pe", &res);
}

#[test]
fn extra_tokens_leave_video_unchanged_and_change_actions() {
    let fx = fastwam_case("robust_training_loss");
    let model = fx.load_model_checked();
    let (batch, draws) = fx.training_inputs().unwrap();
    let base = model.training_forward(&batch, &draws, None).unwrap();
    let extra = ExtraActionTokens {
        tokens: fx.get("robust_wam.queries").unwrap().unsqueeze(0).unwrap(),
        positions: vec![Some(1.0); 8],
    };
    let with = model
        .training_forward(&batch, &draws, Some(&extra))
        .unwrap();
    let dv = (base.stream("video").unwrap() - with.stream("video").unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(dv, 0.0, "video never attends to the action stream");
    let da = (&base.pred_action - &with.pred_action)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(da > 1e-3, "queries influence the actions");
    // bad shapes are clear errors
    let bad = ExtraActionTokens {
        tokens: Tensor::zeros((1, 2, 5), DType::F32, &candle_core::Device::Cpu).unwrap(),
        positions: vec![None; 2],
    };
    let err = model
        .training_forward(&batch, &draws, Some(&bad))
        .unwrap_err()
        .to_string();
    assert!(err.contains("width 5"), "{err}");
}

#[test]
fn checkpointed_step_gives_the_plain_gradients() {
    let fx = fastwam_case("robust_training_loss");
    let model = fx.load_model_checked();
    let queries = Var::from_tensor(fx.get("robust_wam.queries").unwrap()).unwrap();
    let gw = Var::from_tensor(fx.get("robust_wam.align_head.weight").unwrap()).unwrap();
    let gb = Var::from_tensor(fx.get("robust_wam.align_head.bias").unwrap()).unwrap();
    let z = fx.get("input.targets").unwrap().clone();
    let extra = ExtraActionTokens {
        tokens: queries.as_tensor().unsqueeze(0).unwrap(),
        positions: vec![
            Some(1.0),
            Some(1.0),
            Some(3.0),
            Some(3.0),
            Some(5.0),
            Some(5.0),
            Some(7.0),
            Some(7.0),
        ],
    };
    let align = |h: &Tensor| -> candle_core::Result<Tensor> {
        let pred = h
            .broadcast_matmul(&gw.as_tensor().t()?)?
            .broadcast_add(gb.as_tensor())?;
        let dot = (&pred * &z)?.sum(D::Minus1)?;
        let np = pred.sqr()?.sum(D::Minus1)?.sqrt()?.maximum(1e-8)?;
        let nz = z.sqr()?.sum(D::Minus1)?.sqrt()?.maximum(1e-8)?;
        let cos = (dot / (np * nz)?)?;
        (cos.ones_like()? - cos)?.mean_all()? * 0.1
    };
    let (batch, draws) = fx.training_inputs().unwrap();
    // plain
    let out = model
        .training_forward(&batch, &draws, Some(&extra))
        .unwrap();
    let total = (&out.loss + align(out.extra_hidden.as_ref().unwrap()).unwrap()).unwrap();
    let g_plain = total.backward().unwrap();
    // checkpointed
    let step = model
        .training_step_checkpointed(
            &batch,
            &draws,
            Some(&extra),
            &[queries.clone(), gw.clone(), gb.clone()],
            Some(&align),
        )
        .unwrap();
    let r = compare("loss_total", &step.loss_total, &total, 1e-6).unwrap();
    assert!(r.pass, "loss {r:?}");
    assert!(
        compare(
            "reference loss",
            &step.loss_total,
            fx.get("output.loss_total").unwrap(),
            TOL
        )
        .unwrap()
        .pass
    );
    let mut all: Vec<(String, Var)> = model.trainable_vars();
    all.push(("robust_wam.queries".into(), queries.clone()));
    all.push(("robust_wam.align_head.weight".into(), gw.clone()));
    all.push(("robust_wam.align_head.bias".into(), gb.clone()));
    let mut worst = 0f64;
    for (k, v) in &all {
        let a = step
            .grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{k}: no checkpointed grad"));
        let b = g_plain.get(v.as_tensor()).unwrap();
        let c = compare(k, a, b, 1e-6).unwrap();
        worst = worst.max(c.max_abs);
        assert!(c.pass, "{k}: {c:?}");
        let want = fx.get(&format!("grad.{k}")).unwrap();
        assert!(compare(k, a, want, TOL).unwrap().pass, "{k} vs reference");
    }
    eprintln!(
        "checkpointed vs plain: {} grads, worst abs {worst:.3e}",
        all.len()
    );
}
