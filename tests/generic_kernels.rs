//! The device-generic path (what CUDA, Metal and every non-f32 dtype run) against the CPU fast
//! kernels, model by model, on the CPU in f32: each model runs twice on the same inputs, once
//! with the fast kernels and once inside `nn::kernels::with_generic_kernels`, and every output
//! (and, for the training steps, every gradient) is compared.
//!
//! Tolerances (max |fast − generic|, f32): the two paths compute the same formulas and differ
//! only in summation order (the VAE's im2col GEMM vs per-tap conv2d, the teacher's per-head
//! GEMMs vs batched matmuls) or in one rounding of the GELU derivative, so 1e-5 absolute on
//! outputs of magnitude ≲ 10 and 1e-5 relative to the largest gradient entry. The
//! measured differences are printed (`cargo test --test generic_kernels -- --nocapture`) and
//! recorded in docs/gpu.md.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{fastwam_case, fixture_dir, max_abs};
use robust_wam::nn::kernels::{use_fast_cpu, with_generic_kernels};
use robust_wam::robust::fixture::case_config;
use robust_wam::robust::{
    training_step, RobustParams, KEY_HEAD_BIAS, KEY_HEAD_WEIGHT, KEY_QUERIES,
};
use robust_wam::teacher::dinov3::{Dinov3Vit, Kernels};
use robust_wam::wam::fastwam::fixture::FixtureCase;
use robust_wam::wam::fastwam::{FastWamObservation, MotInputs};
use robust_wam::wam::WorldActionModel;

type R = Result<(), Box<dyn std::error::Error>>;

/// Outputs' tolerance (absolute).
const TOL_OUT: f32 = 1e-5;
/// Gradients' tolerance, relative to the largest |gradient| entry.
const TOL_GRAD_REL: f32 = 1e-5;

/// `f` with the fast kernels, then `f` with the generic path forced on this thread.
fn both<T>(f: impl Fn() -> T) -> (T, T) {
    assert!(
        use_fast_cpu(&Device::Cpu, DType::F32),
        "these tests compare against the fast kernels; unset ROBUST_WAM_GENERIC_KERNELS"
    );
    let fast = f();
    let generic = with_generic_kernels(|| {
        assert!(!use_fast_cpu(&Device::Cpu, DType::F32));
        f()
    });
    (fast, generic)
}

fn max_abs_value(t: &Tensor) -> f32 {
    t.to_dtype(DType::F32)
        .and_then(|t| t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("max |t|")
}

/// Compare named tensors; returns the worst absolute difference. Panics above `tol`.
fn check_all(what: &str, fast: &[(String, Tensor)], generic: &[(String, Tensor)], tol: f32) -> f32 {
    assert_eq!(fast.len(), generic.len(), "{what}: different outputs");
    let mut worst = 0f32;
    for ((name, a), (name_b, b)) in fast.iter().zip(generic) {
        assert_eq!(name, name_b);
        let d = max_abs(a, b);
        assert!(
            d <= tol,
            "{what} {name}: max |fast − generic| = {d:.3e} > {tol:.0e}"
        );
        worst = worst.max(d);
    }
    println!(
        "{what}: {} tensors, max |fast − generic| = {worst:.3e}",
        fast.len()
    );
    worst
}

/// Gradients: the tolerance is relative to the largest gradient entry.
fn check_grads(what: &str, fast: &[(String, Tensor)], generic: &[(String, Tensor)]) -> f32 {
    let scale = fast
        .iter()
        .map(|(_, g)| max_abs_value(g))
        .fold(0f32, f32::max);
    let worst = check_all(what, fast, generic, TOL_GRAD_REL * scale.max(1e-30));
    println!(
        "{what}: largest |gradient| {scale:.3e}, worst relative {:.3e}",
        worst / scale.max(1e-30)
    );
    worst
}

#[test]
fn teacher_forward_generic_matches_fused() -> R {
    let dir = fixture_dir("dinov3");
    let inputs = candle_core::safetensors::load(dir.join("inputs.safetensors"), &Device::Cpu)?;
    let mut worst = 0f32;
    for name in ["tiny_a", "tiny_b"] {
        let cfg =
            robust_wam::teacher::Dinov3Config::from_file(&dir.join(name).join("config.json"))?;
        let mut m = Dinov3Vit::load(
            cfg,
            &dir.join(name).join("model.safetensors"),
            &Device::Cpu,
            DType::F32,
        )?;
        m.set_kernels(Kernels::Auto);
        for case in ["b3_224", "b2_112"] {
            let pv = &inputs[&format!("pixel_values.{case}")];
            let (fast, generic) = both(|| {
                let (last, pooler, hidden) = m.forward_with_hidden_states(pv, true).unwrap();
                let mut v = vec![
                    ("last_hidden_state".to_string(), last),
                    ("pooler".into(), pooler),
                ];
                v.extend(
                    hidden
                        .into_iter()
                        .enumerate()
                        .map(|(i, h)| (format!("hidden.{i}"), h)),
                );
                v
            });
            worst = worst.max(check_all(
                &format!("teacher {name} {case}"),
                &fast,
                &generic,
                TOL_OUT,
            ));
        }
    }
    // the switch really changed the kernels: the fused attention sums in another order
    assert!(
        worst > 0.0,
        "fast and generic teacher outputs are bit-identical: was the switch ignored?"
    );
    Ok(())
}

#[test]
fn vae_encode_generic_matches_im2col() -> R {
    let fx = fastwam_case("vae_encode");
    let enc = fx.vae_encoder()?;
    let video = fx.get("input.video")?;
    let image = fx.get("input.image")?;
    let (fast, generic) = both(|| {
        let out = enc.encode(video).unwrap();
        vec![
            ("latents_video".to_string(), out.latents),
            ("encoder_out".into(), out.encoder_out),
            ("mu_logvar".into(), out.mu_logvar),
            ("latents_image".into(), enc.encode_image(image).unwrap()),
        ]
    });
    let worst = check_all("vae encode", &fast, &generic, TOL_OUT);
    assert!(
        worst > 0.0,
        "im2col and per-tap conv outputs are bit-identical: was the switch ignored?"
    );
    Ok(())
}

fn mot_inputs(fx: &FixtureCase) -> MotInputs {
    MotInputs {
        latents_video: fx.get("input.latents_video").unwrap().clone(),
        timestep_video: fx.get_f32s("input.timestep_video").unwrap(),
        latents_action: fx.get("input.latents_action").unwrap().clone(),
        timestep_action: fx.get_f32s("input.timestep_action").unwrap(),
        context: fx.get("input.context").unwrap().clone(),
        context_mask: fx.get("input.context_mask").unwrap().clone(),
        proprio: fx.get("input.proprio").unwrap().clone(),
    }
}

#[test]
fn fastwam_forward_and_sampler_generic_match_fast() -> R {
    let fx = fastwam_case("mot_forward");
    let model = fx.model()?;
    let inp = mot_inputs(&fx);
    let (fast, generic) = both(|| {
        let out = model.forward(&inp, None, None).unwrap();
        vec![
            ("pred_video".to_string(), out.pred_video),
            ("pred_action".into(), out.pred_action),
        ]
    });
    check_all("fastwam forward", &fast, &generic, TOL_OUT);

    let fx = fastwam_case("action_sampling");
    let model = fx.model()?;
    let obs = FastWamObservation {
        first_frame_latents: fx.get("input.first_frame_latents")?.clone(),
        context: fx.get("input.context")?.clone(),
        context_mask: fx.get("input.context_mask")?.clone(),
        proprio: fx.get("input.proprio")?.clone(),
    };
    let noise = fx.get("input.initial_noise")?;
    let (fast, generic) = both(|| {
        let out = model.infer_action(&obs, noise, 10, None).unwrap();
        vec![("action".to_string(), out.action)]
    });
    check_all("fastwam sampler (10 steps)", &fast, &generic, TOL_OUT);
    Ok(())
}

#[test]
fn fastwam_training_step_generic_matches_fast() -> R {
    let fx = fastwam_case("training_loss");
    let model = fx.model()?;
    let (batch, draws) = fx.training_inputs()?;
    let vars = model.named_vars();
    let ((loss_f, grads_f), (loss_g, grads_g)) = both(|| {
        let out = model.training_loss(&batch, &draws, None).unwrap();
        let grads = out.loss_total.backward().unwrap();
        let g: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| {
                let g = grads
                    .get(v.as_tensor())
                    .unwrap_or_else(|| panic!("no gradient reaches {k}"));
                (k.clone(), g.clone())
            })
            .collect();
        (vec![("loss_total".to_string(), out.loss_total)], g)
    });
    check_all("fastwam training loss", &loss_f, &loss_g, TOL_OUT);
    let worst = check_grads("fastwam gradients", &grads_f, &grads_g);
    // the fused GELU backward rounds its derivative differently from candle's op chain
    assert!(
        worst > 0.0,
        "fast and generic gradients are bit-identical: was the switch ignored?"
    );
    Ok(())
}

#[test]
fn robust_training_step_with_queries_generic_matches_fast() -> R {
    let fx = fastwam_case("robust_training_loss");
    let model = fx.model()?;
    let cfg = case_config(&fx.json)?;
    let mut tensors = std::collections::BTreeMap::new();
    for k in [KEY_QUERIES, KEY_HEAD_WEIGHT, KEY_HEAD_BIAS] {
        tensors.insert(k.to_string(), fx.get(k)?.clone());
    }
    let params = RobustParams::from_tensors(&tensors, &cfg, model.action_width(), DType::F32)?;
    let (batch, draws) = fx.training_inputs()?;
    let targets = fx.get("input.targets")?;
    let mut vars = model.trainable_vars();
    vars.extend(params.named_vars());
    let ((out_f, grads_f), (out_g, grads_g)) = both(|| {
        let s = training_step(&model, &cfg, Some(&params), &batch, &draws, Some(targets)).unwrap();
        let g: Vec<(String, Tensor)> = vars
            .iter()
            .map(|(k, v)| {
                let g = s
                    .grads
                    .get(v.as_tensor())
                    .unwrap_or_else(|| panic!("no gradient reaches {k}"));
                (k.clone(), g.clone())
            })
            .collect();
        let out = vec![
            ("loss_total".to_string(), s.loss_total),
            ("loss_align".into(), s.loss_align.expect("K > 0")),
            ("cos_per_query".into(), s.cos.expect("K > 0")),
            ("pred_action".into(), s.pred_action),
        ];
        (out, g)
    });
    check_all("robust step outputs", &out_f, &out_g, TOL_OUT);
    check_grads(
        "robust step gradients (model + queries + head)",
        &grads_f,
        &grads_g,
    );
    Ok(())
}
