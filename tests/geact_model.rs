//! GE-Act model behaviour beyond the reference fixtures: every trainable tensor of the action
//! step gets a non-zero gradient (except the video head, which the action loss never reaches),
//! in f32 and bf16; bf16 stays close to f32; Robust-WAM queries reach their gradient; the
//! diffusers checkpoint directory round-trips; strict loading names what is wrong.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use robust_wam::wam::geact::fixture::GeActFixture;
use robust_wam::wam::geact::{checkpoint, GeAct};
use robust_wam::wam::{ExtraActionTokens, WorldActionModel};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/geact")
}

fn fixture() -> GeActFixture {
    GeActFixture::load(&dir(), "training_loss", &Device::Cpu).unwrap()
}

const VIDEO_HEAD: &[&str] = &["scale_shift_table", "proj_out.weight", "proj_out.bias"];

fn check_grads(model: &GeAct, dtype: DType) -> f32 {
    let fx = fixture();
    let (batch, draws) = fx.training_inputs().unwrap();
    let q = candle_core::Var::from_tensor(
        &(Tensor::ones((1, 3, model.action_width()), DType::F32, &Device::Cpu).unwrap() * 0.5)
            .unwrap()
            .to_dtype(dtype)
            .unwrap(),
    )
    .unwrap();
    let extra = ExtraActionTokens {
        tokens: q.as_tensor().clone(),
        positions: vec![Some(2.0), Some(5.0), None],
    };
    let out = model
        .training_forward(&batch, &draws, Some(&extra))
        .unwrap();
    let h = out.extra_hidden.clone().unwrap();
    assert_eq!(h.dims(), &[2, 3, model.action_width()]);
    let total = (&out.loss
        + h.to_dtype(DType::F32)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap())
    .unwrap();
    let grads = total.backward().unwrap();
    let mut zero = vec![];
    for (k, v) in model.trainable_vars() {
        let g = grads.get(v.as_tensor());
        let n = g
            .map(|g| {
                g.to_dtype(DType::F32)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        if VIDEO_HEAD.contains(&k.as_str()) {
            assert!(
                n == 0.0,
                "{k}: the video head is outside the action loss's graph"
            );
        } else if n == 0.0 {
            zero.push(k);
        }
    }
    assert!(zero.is_empty(), "{dtype:?}: no gradient reaches {zero:?}");
    let gq = grads
        .get(q.as_tensor())
        .expect("the queries get a gradient");
    assert!(
        gq.to_dtype(DType::F32)
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
    out.loss
        .to_dtype(DType::F32)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn every_trainable_tensor_gets_a_gradient_in_f32_and_bf16() {
    let fx = fixture();
    let l32 = check_grads(&fx.geact(DType::F32).unwrap(), DType::F32);
    let l16 = check_grads(&fx.geact(DType::BF16).unwrap(), DType::BF16);
    let rel = ((l16 - l32) / l32).abs();
    println!("loss f32 {l32:.6} bf16 {l16:.6} (rel {rel:.2e})");
    assert!(rel < 0.05, "bf16 loss {l16} too far from f32 {l32}");
}

#[test]
fn bf16_sampling_stays_close_to_f32() {
    let fx = GeActFixture::load(&dir(), "action_sampling", &Device::Cpu).unwrap();
    let run = |dt: DType| {
        let m = fx.geact(dt).unwrap();
        let obs = robust_wam::wam::geact::GeActObservation {
            mem_latents: Tensor::zeros((2, 16, 2, 2, 3), DType::F32, &Device::Cpu).unwrap(),
            video_noise: fx
                .get("input.video_noise")
                .unwrap()
                .narrow(2, 2, 2)
                .unwrap()
                .contiguous()
                .unwrap(),
            state: Some(fx.get("input.history_action_state").unwrap().clone()),
            text: fx.get("input.prompt_embeds").unwrap().clone(),
            text_mask: fx.get("input.prompt_attention_mask").unwrap().clone(),
            n_view: 2,
        };
        m.sample_actions(&obs, fx.get("input.action_noise").unwrap(), 10, None)
            .unwrap()
    };
    let a = run(DType::F32);
    let b = run(DType::BF16);
    let d = (a.clone() - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let m = a
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    println!("bf16 vs f32 chunk: max abs {d:.3e} (max |a| {m:.3})");
    assert!(d / m < 0.1, "bf16 sampling drifts: {d} of {m}");
}

#[test]
fn checkpoint_dir_round_trips_and_strict_loading_names_problems() {
    let fx = fixture();
    let model = fx.geact(DType::F32).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("step_1");
    model.save_checkpoint(&out, 1).unwrap();
    assert!(out.join("config.json").is_file() && out.join(checkpoint::WEIGHTS).is_file());
    // the written config.json carries the action-expert settings, so it loads on its own
    let back = checkpoint::load_dir(&out, None, &Device::Cpu, DType::F32).unwrap();
    for (k, t) in model.dit.state_dict() {
        let u = &back.state_dict()[&k];
        let d = (t - u)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0, "{k}");
    }
    // the reference's own config.json lacks them: without the model config it is refused
    let e = checkpoint::load_dir(&dir().join("checkpoint"), None, &Device::Cpu, DType::F32)
        .unwrap_err()
        .to_string();
    assert!(e.contains("action_num_attention_heads"), "{e}");
    // a missing and a mis-shaped tensor are both named
    let mut t = checkpoint::read_tensors(&dir().join("checkpoint")).unwrap();
    t.remove("action_proj_out.bias");
    t.insert(
        "proj_in.weight".into(),
        Tensor::zeros((3, 3), DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert(
        "extra.weight".into(),
        Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap(),
    );
    let e = robust_wam::wam::geact::GeActDit::from_tensors(
        &fx.dit_config().unwrap(),
        t,
        "ck",
        &Device::Cpu,
        DType::F32,
    )
    .unwrap_err()
    .to_string();
    for want in [
        "missing: action_proj_out.bias",
        "mis-shaped: proj_in.weight",
        "unexpected: extra.weight",
    ] {
        assert!(e.contains(want), "{want} not in {e}");
    }
}

#[test]
fn draws_are_seeded_and_fit_the_batch() {
    let fx = fixture();
    let model = fx.geact(DType::F32).unwrap();
    let (batch, _) = fx.training_inputs().unwrap();
    let mut r1 = rand::rngs::StdRng::seed_from_u64(7);
    let mut r2 = rand::rngs::StdRng::seed_from_u64(7);
    let a = model.draw(&batch, &mut r1).unwrap();
    let b = model.draw(&batch, &mut r2).unwrap();
    assert_eq!(a.u_timestep, b.u_timestep);
    assert_eq!(a.noise_video.dims(), &[4, 16, 4, 2, 3]);
    let l1 = model
        .training_forward(&batch, &a, None)
        .unwrap()
        .loss
        .to_scalar::<f32>()
        .unwrap();
    let l2 = model
        .training_forward(&batch, &b, None)
        .unwrap()
        .loss
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(l1, l2);
}

/// `gradient_checkpointing: true` (the reference's training setting) recomputes every block in
/// the backward and gives the plain backward's loss and gradients — every DiT tensor, the
/// queries and a tensor of the extra loss — up to float rounding, with and without queries.
#[test]
fn checkpointed_step_gives_the_plain_gradients() {
    use robust_wam::wam::parity::compare_with;
    let fx = fixture();
    let mut cfg = fx.geact_config().unwrap();
    let plain = GeAct::new(fx.model(DType::F32).unwrap(), &cfg).unwrap();
    cfg.gradient_checkpointing = true;
    let ckpt = GeAct::new(fx.model(DType::F32).unwrap(), &cfg).unwrap();
    let (batch, draws) = fx.training_inputs().unwrap();
    let d = plain.action_width();
    let q = candle_core::Var::from_tensor(
        &robust_wam::wam::randn(
            &mut rand::rngs::StdRng::seed_from_u64(5),
            &[1, 3, d],
            &Device::Cpu,
        )
        .unwrap(),
    )
    .unwrap();
    let w = candle_core::Var::from_tensor(
        &robust_wam::wam::randn(
            &mut rand::rngs::StdRng::seed_from_u64(6),
            &[4, d],
            &Device::Cpu,
        )
        .unwrap(),
    )
    .unwrap();
    let extra = ExtraActionTokens {
        tokens: q.as_tensor().clone(),
        positions: vec![Some(2.0), Some(5.0), None],
    };
    let head = |h: &Tensor| -> candle_core::Result<Tensor> {
        h.broadcast_matmul(&w.as_tensor().t()?)?.sqr()?.mean_all()? * 0.1
    };
    for with_queries in [false, true] {
        let ex = with_queries.then_some(&extra);
        let loss: Option<robust_wam::wam::ExtraLoss> = with_queries.then_some(&head);
        let extra_vars = if with_queries {
            vec![q.clone(), w.clone()]
        } else {
            vec![]
        };
        let a = plain
            .training_step(&batch, &draws, ex, &extra_vars, loss)
            .unwrap();
        let b = ckpt
            .training_step(&batch, &draws, ex, &extra_vars, loss)
            .unwrap();
        let c = compare_with("loss", &b.loss, &a.loss, 1e-6, 1e-5).unwrap();
        assert!(c.pass, "{c:?}");
        let mut vars: Vec<(String, candle_core::Var)> = plain
            .trainable_vars()
            .into_iter()
            .zip(ckpt.trainable_vars())
            .map(|((k, _), (_, v))| (k, v))
            .collect();
        let pv: Vec<candle_core::Var> = plain.trainable_vars().into_iter().map(|x| x.1).collect();
        let (mut worst, mut n) = (0f64, 0);
        for (i, (k, v)) in vars.drain(..).enumerate() {
            let gp = a.grads.get(pv[i].as_tensor());
            let gc = b.grads.get(v.as_tensor());
            match (gp, gc) {
                (None, None) => assert!(VIDEO_HEAD.contains(&k.as_str()), "{k}: no gradient"),
                (Some(gp), Some(gc)) => {
                    let c = compare_with(&k, gc, gp, 1e-6, 1e-4).unwrap();
                    assert!(c.pass, "{k}: {c:?}");
                    worst = worst.max(c.max_abs);
                    n += 1;
                }
                _ => panic!("{k}: a gradient in one path only"),
            }
        }
        for v in &extra_vars {
            let c = compare_with(
                "extra",
                b.grads.get(v.as_tensor()).expect("extra var grad"),
                a.grads.get(v.as_tensor()).unwrap(),
                1e-6,
                1e-4,
            )
            .unwrap();
            assert!(c.pass, "{c:?}");
        }
        eprintln!(
            "checkpointed vs plain (queries: {with_queries}): {n} gradients, worst abs {worst:.2e}"
        );
    }
}
