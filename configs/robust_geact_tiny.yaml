# Tiny CPU debug config for GE-Act: the committed MetaWorld dataset (64×64 PNG frames, 2
# cameras, 4-d actions, 18-d state), a random-initialised tiny GE-Act
# (configs/robust_geact_tiny_model.yaml), the fixture's tiny LTX VAE, and a deterministic text
# stand-in per task string. Targets as configs/robust_tiny.yaml (tiny DINOv3, d_z = 64):
# `robust-wam extract-targets --dataset tests/fixtures/datasets/mw-v30-image
#   --teacher tests/fixtures/dinov3/tiny_a --out runs/targets/mw-v30-image`.
# K = T_f × C = 4 × 2 = 8 queries at τ = 2, 4, 6, 8 of the T = 8 action rows (GE-Act's video
# stride is action_chunk / chunk = 8 / 9 → 1, so data.action_video_freq_ratio is 1).
# GE-Act's optimiser recipe (constant LR after warm-up), with a short warm-up.
# Relative paths below are relative to this file's directory (configs/).
name: robust_geact_tiny
model:
  family: geact
  config: robust_geact_tiny_model.yaml
  checkpoint: null
  init_seed: 0
  vae: ../tests/fixtures/geact/vae
  dtype: f32
data:
  dataset: ../tests/fixtures/datasets/mw-v30-image
  targets: ../runs/targets/mw-v30-image
  action_key: action
  state_key: observation.state
  video_cameras: [observation.images.corner, observation.images.gripper]
  image_size: [64, 64]
  action_video_freq_ratio: 1
  text:
    kind: stand_in
  text_len: 8
robust:
  t_f: 4
  cameras: [observation.images.corner, observation.images.gripper]
  frame_stride: 2
  d_z: 64
  lambda_align: 0.1
  ablation: none
  query_init_std: 0.02
optim:
  lr: 1.0e-4
  betas: [0.9, 0.95]
  eps: 1.0e-8
  weight_decay: 1.0e-5
  warmup_steps: 2
  min_lr_ratio: 1.0
  grad_clip: 1.0
train:
  batch_size: 2
  grad_accum: 1
  steps: 20
  seed: 0
  log_every: 5
  save_every: 10
  eval_every: 0
  output_dir: ../runs/robust_geact_tiny
  device: cpu
