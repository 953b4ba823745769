# Tiny CPU debug config: the committed MetaWorld dataset (64×64 PNG frames, 2 cameras, 4-d
# actions, 18-d state), a random-initialised tiny FastWAM (configs/robust_tiny_model.yaml),
# the fixture's tiny Wan2.2 VAE, and a deterministic text stand-in per task string.
# Targets: `robust-wam extract-targets --dataset tests/fixtures/datasets/mw-v30-image
#   --teacher tests/fixtures/dinov3/tiny_a --out runs/targets/mw-v30-image` (tiny DINOv3, d_z = 64).
# K = T_f × C = 4 × 2 = 8 queries at τ = 2, 4, 6, 8 of the L = 8 action steps.
# Consistent with the model's frame layout (checked at start, docs/finetune.md): with
# action_video_freq_ratio 1 the clip's 8 future video frames are every action step, Δ = 2 is a
# multiple of that stride and T_f·Δ = 8 = L, so the targets are every other predicted frame.
# Relative paths below are relative to this file's directory (configs/), not the working
# directory; a hub id (org/name[@rev]) works for model.checkpoint, model.vae and data.dataset.
name: robust_tiny
model:
  family: fastwam
  config: robust_tiny_model.yaml
  checkpoint: null
  init_seed: 0
  vae: ../tests/fixtures/fastwam/vae_encode.safetensors
  vae_config:
    dim: 8
    z_dim: 48
    dim_mult: [1, 2, 4, 4]
    num_res_blocks: 2
    temperal_downsample: [false, true, true]
  dtype: f32
data:
  dataset: ../tests/fixtures/datasets/mw-v30-image
  targets: ../runs/targets/mw-v30-image
  action_key: action
  state_key: observation.state
  video_cameras: [observation.images.corner, observation.images.gripper]
  image_size: [64, 64]
  # L = 8 actions, 9 pixel frames t..t+8 → 3 latent frames (as the tiny reference fixtures)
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
  weight_decay: 1.0e-2
  warmup_ratio: 0.05
  min_lr_ratio: 0.01
  grad_clip: 1.0
train:
  batch_size: 2
  grad_accum: 1
  steps: 40
  seed: 0
  log_every: 5
  save_every: 20
  eval_every: 0
  output_dir: ../runs/robust_tiny
  device: cpu
