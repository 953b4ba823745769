//! FastWAM on synthetic configs: other head dims, the mask's consequences, cached vs joint
//! sampling, and a non-zero gradient on every trainable tensor.

mod common;

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use common::{fastwam_case, max_abs};
use rand::SeedableRng;
use robust_wam::wam::fastwam::config::FastWamConfig;
use robust_wam::wam::fastwam::{FastWam, FastWamBatch, FastWamObservation, MotInputs};
use robust_wam::wam::{ExtraActionTokens, WorldActionModel};

fn cfg_with_head_dim(dh: usize) -> FastWamConfig {
    let s = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/fastwam_tiny.yaml"),
    )
    .unwrap();
    FastWamConfig::from_yaml_str(&s.replace("attn_head_dim: 24", &format!("attn_head_dim: {dh}")))
        .unwrap()
}

fn randn(seed: u64, shape: &[usize]) -> Tensor {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| robust_wam::wam::fastwam::normal(&mut rng))
        .collect();
    Tensor::from_vec(v, shape.to_vec(), &Device::Cpu).unwrap()
}

fn inputs(f: usize, seed: u64) -> MotInputs {
    let dev = Device::Cpu;
    MotInputs {
        latents_video: randn(seed, &[1, 48, f, 4, 6]),
        timestep_video: vec![640.0],
        latents_action: randn(seed + 1, &[1, 8, 7]),
        timestep_action: vec![812.5],
        context: randn(seed + 2, &[1, 5, 32]),
        context_mask: Tensor::ones((1, 5), DType::U8, &dev).unwrap(),
        proprio: randn(seed + 3, &[1, 8]),
    }
}

#[test]
fn other_head_dims_run_and_keep_the_mask_consequences() {
    for dh in [12usize, 48, 128] {
        let model = FastWam::random(&cfg_with_head_dim(dh), 7, &Device::Cpu, DType::F32).unwrap();
        let a = inputs(3, 10);
        let out = model.forward(&a, None, None).unwrap();
        assert_eq!(out.pred_video.dims(), &[1, 48, 3, 4, 6], "dh {dh}");
        assert_eq!(out.pred_action.dims(), &[1, 8, 7], "dh {dh}");
        // (b) actions do not depend on the noisy future frames; (a) nor does frame 0's video
        let mut b = a.clone();
        let future = randn(99, &[1, 48, 2, 4, 6]);
        b.latents_video =
            Tensor::cat(&[&a.latents_video.narrow(2, 0, 1).unwrap(), &future], 2).unwrap();
        let out_b = model.forward(&b, None, None).unwrap();
        assert!(
            max_abs(&out.pred_action, &out_b.pred_action) < 1e-5,
            "dh {dh}"
        );
        let f0 = |t: &Tensor| t.narrow(2, 0, 1).unwrap();
        assert!(
            max_abs(&f0(&out.pred_video), &f0(&out_b.pred_video)) < 1e-5,
            "dh {dh}"
        );
        // (c) video does not depend on the action stream
        let mut c = a.clone();
        c.latents_action = randn(123, &[1, 8, 7]);
        let out_c = model.forward(&c, None, None).unwrap();
        assert_eq!(max_abs(&out.pred_video, &out_c.pred_video), 0.0, "dh {dh}");
        assert!(
            max_abs(&out.pred_action, &out_c.pred_action) > 1e-4,
            "dh {dh}"
        );
    }
}

#[test]
fn cached_sampler_step_equals_joint_forward() {
    let model = FastWam::random(&cfg_with_head_dim(48), 3, &Device::Cpu, DType::F32).unwrap();
    let a = inputs(3, 20);
    let extra = ExtraActionTokens {
        tokens: randn(5, &[1, 3, 32]),
        positions: vec![Some(1.0), None, Some(2.5)],
    };
    let joint = model.forward(&a, Some(&extra), None).unwrap();
    let (ctx, cm) = model
        .append_proprio(&a.context, &a.context_mask, &a.proprio)
        .unwrap();
    assert_eq!(cm.dims(), &[1, 6]);
    let cache = model
        .prefill_video_cache(&a.latents_video.narrow(2, 0, 1).unwrap(), &ctx, None)
        .unwrap();
    let (v, h) = model
        .action_velocity_cached(&a.latents_action, 812.5, &ctx, None, &cache, Some(&extra))
        .unwrap();
    assert!(max_abs(&v, &joint.pred_action) < 1e-5);
    assert!(max_abs(&h.unwrap(), &joint.extra_hidden.unwrap()) < 1e-5);
    // the trait's sampler runs end to end
    let obs = FastWamObservation {
        first_frame_latents: a.latents_video.narrow(2, 0, 1).unwrap(),
        context: a.context.clone(),
        context_mask: a.context_mask.clone(),
        proprio: a.proprio.clone(),
    };
    let act = model
        .sample_actions(&obs, &randn(8, &[1, 8, 7]), 4, None)
        .unwrap();
    assert_eq!(act.dims(), &[1, 8, 7]);
}

#[test]
fn every_trainable_tensor_gets_a_nonzero_gradient() {
    let model = FastWam::random(&cfg_with_head_dim(24), 11, &Device::Cpu, DType::F32).unwrap();
    let dev = Device::Cpu;
    let batch = FastWamBatch {
        clean_latents: randn(1, &[2, 48, 3, 4, 6]),
        action: randn(2, &[2, 8, 7]),
        context: randn(3, &[2, 5, 32]),
        context_mask: Tensor::ones((2, 5), DType::U8, &dev).unwrap(),
        proprio: randn(4, &[2, 8, 8]),
        image_is_pad: None,
        action_is_pad: None,
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let draws = model.draw(&batch, &mut rng).unwrap();
    let extra = ExtraActionTokens {
        tokens: randn(5, &[1, 4, 32]),
        positions: vec![Some(1.0), Some(3.0), None, Some(7.0)],
    };
    let out = model
        .training_forward(&batch, &draws, Some(&extra))
        .unwrap();
    // make the extra outputs part of the loss, as the alignment loss does
    let loss = (&out.loss + out.extra_hidden.unwrap().sqr().unwrap().mean_all().unwrap()).unwrap();
    let grads = loss.backward().unwrap();
    let vars = model.trainable_vars();
    assert_eq!(vars.len(), 139);
    for (k, v) in vars {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{k}: no gradient"));
        let s = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s > 0.0 && s.is_finite(), "{k}: gradient sum {s}");
    }
    assert_eq!(model.action_width(), 32);
    assert_eq!(model.action_horizon(), 8);
}

#[test]
fn bf16_model_tracks_f32_on_the_fixture_weights() {
    let fx = fastwam_case("training_loss");
    let (batch, draws) = fx.training_inputs().unwrap();
    let ck = robust_wam::wam::fastwam::checkpoint::read_checkpoint(&common::fixture(
        "fastwam",
        "checkpoint_tiny_bf16.pt",
    ))
    .unwrap();
    let m16 = FastWam::from_tensors(
        fx.dit_config().unwrap(),
        ck.tensors.clone(),
        "bf16",
        &Device::Cpu,
        DType::BF16,
    )
    .unwrap();
    let m32 = FastWam::from_tensors(
        fx.dit_config().unwrap(),
        ck.tensors,
        "bf16",
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
    let o16 = m16.training_loss(&batch, &draws, None).unwrap();
    let o32 = m32.training_loss(&batch, &draws, None).unwrap();
    // timesteps are rounded to bf16 before noising/embedding/weighting (reference pitfall 10)
    for t in &o16.timestep_video {
        assert_eq!(*t, half::bf16::from_f32(*t).to_f32());
    }
    let p16 = o16.forward.pred_action.to_dtype(DType::F32).unwrap();
    let rel = max_abs(&p16, &o32.forward.pred_action)
        / o32
            .forward
            .pred_action
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
    assert!(rel < 0.1, "bf16 vs f32 pred_action rel {rel}");
    let g = o16.loss_total.backward().unwrap();
    for (k, v) in m16.trainable_vars() {
        let gk = g
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{k}: no bf16 gradient"));
        assert_eq!(gk.dtype(), DType::BF16);
    }
}

#[test]
fn training_step_with_checkpointing_config_matches_plain() {
    let plain_cfg = cfg_with_head_dim(48);
    let mut ck_cfg = plain_cfg.clone();
    ck_cfg.video_dit_config.use_gradient_checkpointing = true;
    let plain = FastWam::random(&plain_cfg, 5, &Device::Cpu, DType::F32).unwrap();
    let ck = FastWam::random(&ck_cfg, 5, &Device::Cpu, DType::F32).unwrap();
    assert!(ck.gradient_checkpointing() && !plain.gradient_checkpointing());
    let dev = Device::Cpu;
    let batch = FastWamBatch {
        clean_latents: randn(1, &[2, 48, 3, 4, 6]),
        action: randn(2, &[2, 8, 7]),
        context: randn(3, &[2, 5, 32]),
        context_mask: Tensor::ones((2, 5), DType::U8, &dev).unwrap(),
        proprio: randn(4, &[2, 8, 8]),
        image_is_pad: None,
        action_is_pad: Some(Tensor::new(&[[0u8, 0, 0, 0, 0, 0, 1, 1], [0; 8]], &dev).unwrap()),
    };
    let draws = plain
        .draw(&batch, &mut rand::rngs::StdRng::seed_from_u64(9))
        .unwrap();
    let q = candle_core::Var::from_tensor(&randn(6, &[1, 2, 32])).unwrap();
    let extra = ExtraActionTokens {
        tokens: q.as_tensor().clone(),
        positions: vec![Some(3.0), None],
    };
    let el = |h: &Tensor| h.sqr()?.mean_all();
    let a = plain
        .training_step(
            &batch,
            &draws,
            Some(&extra),
            std::slice::from_ref(&q),
            Some(&el),
        )
        .unwrap();
    let b = ck
        .training_step(
            &batch,
            &draws,
            Some(&extra),
            std::slice::from_ref(&q),
            Some(&el),
        )
        .unwrap();
    assert!(max_abs(&a.loss, &b.loss) < 1e-6);
    let mut pairs: Vec<(Tensor, Tensor)> = plain
        .trainable_vars()
        .into_iter()
        .zip(ck.trainable_vars())
        .map(|((ka, va), (kb, vb))| {
            assert_eq!(ka, kb);
            (
                a.grads.get(va.as_tensor()).unwrap().clone(),
                b.grads.get(vb.as_tensor()).unwrap().clone(),
            )
        })
        .collect();
    pairs.push((
        a.grads.get(q.as_tensor()).unwrap().clone(),
        b.grads.get(q.as_tensor()).unwrap().clone(),
    ));
    for (ga, gb) in pairs {
        let scale = ga
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .max(1e-6);
        assert!(
            max_abs(&ga, &gb) / scale < 1e-4,
            "checkpointed grad differs"
        );
    }
}
