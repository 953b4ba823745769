//! The finetune data pipeline on the committed MetaWorld dataset (`mw-v30-image`, 64×64 PNG,
//! 2 cameras): windows → frames → the fixture's tiny Wan2.2 VAE → latents, min/max-normalised
//! actions and proprio with pad flags, the text stand-in; then a few baseline training steps
//! of a random-initialised tiny FastWAM (`configs/robust_tiny_model.yaml`) through the trainer.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use robust_wam::data::LeRobotDataset;
use robust_wam::policy::TextSpec;
use robust_wam::robust::Ablation;
use robust_wam::train::config::FinetuneConfig;
use robust_wam::train::data::{text_stand_in, LeRobotSource, SourceSpec};
use robust_wam::train::run::{RunDir, RunMode};
use robust_wam::train::trainer::{BatchSource, LoopConfig, Trainer};
use robust_wam::util::ProgressMode;
use robust_wam::wam::fastwam::config::FastWamConfig;
use robust_wam::wam::fastwam::vae::{VaeConfig, WanVaeEncoder};
use robust_wam::wam::fastwam::FastWam;
use robust_wam::wam::WorldActionModel;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn tiny_vae() -> WanVaeEncoder {
    let cfg = VaeConfig {
        dim: 8,
        z_dim: 48,
        dim_mult: vec![1, 2, 4, 4],
        num_res_blocks: 2,
        temperal_downsample: vec![false, true, true],
    };
    let t = candle_core::safetensors::load(
        root().join("tests/fixtures/fastwam/vae_encode.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let w: HashMap<String, Tensor> = t
        .into_iter()
        .filter(|(k, _)| k.starts_with("model."))
        .collect();
    WanVaeEncoder::from_tensors(&cfg, w, "vae_encode.safetensors", &Device::Cpu).unwrap()
}

#[test]
fn tiny_pipeline_builds_batches_and_trains() {
    let cfg = FinetuneConfig::load(
        &root().join("configs/robust_tiny.yaml"),
        &["robust.ablation=baseline".to_string()],
    )
    .unwrap();
    cfg.validate().unwrap();
    let mcfg: FastWamConfig =
        serde_yaml::from_str(&std::fs::read_to_string(root().join(&cfg.model.config)).unwrap())
            .unwrap();
    let model = FastWam::random(&mcfg, 0, &Device::Cpu, candle_core::DType::F32).unwrap();
    let ds = LeRobotDataset::open(&root().join(&cfg.data.dataset)).unwrap();
    let spec = SourceSpec {
        batch_size: 2,
        horizon: model.action_horizon(),
        ratio: cfg.data.action_video_freq_ratio,
        video_cameras: cfg.data.video_cameras.clone(),
        image_size: cfg.data.image_size,
        action_key: cfg.data.action_key.clone(),
        state_key: cfg.data.state_key.clone(),
        text: TextSpec::StandIn {
            context_len: 8,
            dim: mcfg.video_dit_config.text_dim,
        },
        delta_action_dims: vec![],
        seed: 3,
    };
    let mut src =
        LeRobotSource::new(ds, None, cfg.robust.clone(), tiny_vae(), spec, Device::Cpu).unwrap();
    // the window order is a pure function of the position
    assert_eq!(src.window(5), src.window(5));
    let (b, z) = src.get(0).unwrap();
    assert!(z.is_none());
    assert_eq!(b.clean_latents.dims(), [2, 48, 3, 4, 8]);
    assert_eq!(b.action.dims(), [2, 8, 4]);
    assert_eq!(b.proprio.dims(), [2, 8, 18]);
    assert_eq!(b.image_is_pad.as_ref().unwrap().dims(), [2, 9]);
    let a = b.action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(a.iter().all(|x| (-5.0..=5.0).contains(x)));
    // the stand-in is deterministic per task and differs between tasks
    assert_eq!(text_stand_in("reach", 2, 3), text_stand_in("reach", 2, 3));
    assert_ne!(text_stand_in("reach", 2, 3), text_stand_in("push", 2, 3));
    // a few baseline steps through the trainer
    assert_eq!(cfg.robust.ablation, Ablation::Baseline);
    let tmp = tempfile::tempdir().unwrap();
    let (run, _) = RunDir::open(&tmp.path().join("run"), RunMode::Fresh).unwrap();
    run.write_config(&cfg.to_yaml()).unwrap();
    let lc = LoopConfig {
        steps: 3,
        grad_accum: 1,
        seed: 3,
        log_every: 1,
        save_every: 3,
        stop_after: None,
        progress: ProgressMode::None,
    };
    let mut t = Trainer::new(
        &model,
        cfg.robust.clone(),
        None,
        cfg.optim.clone(),
        lc,
        run,
        None,
    )
    .unwrap();
    let m = t.fit(&mut src).unwrap();
    assert_eq!(m.len(), 3);
    assert!(m.iter().all(|m| m.loss.is_finite() && m.loss > 0.0));
    assert!(tmp
        .path()
        .join("run/checkpoints/000003/model.safetensors")
        .exists());
    assert!(std::fs::read_to_string(tmp.path().join("run/config.yaml"))
        .unwrap()
        .contains("kind: stand_in"));
}
