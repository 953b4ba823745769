# Robust-WAM on FastWAM-RoboTwin at real scale: 3 cameras (head + two wrists), so the paper's
# K = T_f × C = 8 × 3 = 24 queries at τ_j = 4j (Δ = 4), DINOv3 ViT-B/16 targets (d_z = 768),
# FastWAM's optimiser recipe. The model config is configs/fastwam_robotwin.yaml (the reference's
# RoboTwin recipe: 14-d bimanual actions and state, 33 frames at action_video_freq_ratio 4).
# Not the reference's data side yet: the data pipeline concatenates the cameras side by side
# at image_size each (here 3 × 224×224 → 224×672) and min/max-normalises; the reference lays
# them out as cam_high 256×320 above the two wrists 128×160 (384×320) and uses z-score
# normalisation, so a reference RoboTwin checkpoint sees a different image layout here.
# Relative paths below are relative to this file's directory (configs/), not the working
# directory; a hub id (org/name[@rev]) works for model.checkpoint, model.vae and data.dataset.
name: robust_fastwam_robotwin
model:
  family: fastwam
  config: fastwam_robotwin.yaml
  # the released FastWAM-RoboTwin weights (huggingface.co/yuanty/fastwam)
  checkpoint: ../checkpoints/fastwam_release/robotwin_uncond_3cam_384.pt
  vae: ../checkpoints/Wan2.2-TI2V-5B/Wan2.2_VAE.pth
  dtype: bf16
  vae_config:
    dim: 160
    z_dim: 48
    dim_mult: [1, 2, 4, 4]
    num_res_blocks: 2
    temperal_downsample: [false, true, true]
data:
  dataset: ../data/robotwin_lerobot
  targets: ../runs/targets/robotwin
  action_key: action
  state_key: observation.state
  video_cameras: [observation.images.cam_high, observation.images.cam_left_wrist, observation.images.cam_right_wrist]
  image_size: [224, 224]
  action_video_freq_ratio: 4
  text:
    kind: umt5_cache
    dir: ../data/robotwin_lerobot/text_embeds
robust:
  t_f: 8
  cameras: [observation.images.cam_high, observation.images.cam_left_wrist, observation.images.cam_right_wrist]
  frame_stride: 4
  d_z: 768
  lambda_align: 0.1
  ablation: none
optim:
  lr: 1.0e-4
  betas: [0.9, 0.95]
  weight_decay: 1.0e-2
  warmup_ratio: 0.05
  min_lr_ratio: 0.01
  grad_clip: 1.0
train:
  batch_size: 16
  grad_accum: 1
  steps: 30000
  seed: 42
  log_every: 50
  save_every: 2000
  eval_every: 0
  output_dir: ../runs/robust_fastwam_robotwin
  device: cuda
