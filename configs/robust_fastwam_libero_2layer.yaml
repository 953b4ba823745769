# Robust-WAM at real width and reduced depth on a CPU (docs/scale.md): the 2-layer full-width
# FastWAM of configs/fastwam_libero_2layer.yaml, random init, with the real LIBERO token layout:
# 2 cameras at 224×224 side by side (224×448 → latents [48, 3, 14, 28] → 294 video tokens),
# L = 32 actions, 33 frames at action_video_freq_ratio 4 (9 video frames), 128 text tokens of
# width 4096 (+1 proprio token), K = T_f × C = 8 × 2 = 16 queries at Δ = 4, batch 1.
# What is NOT the real recipe (and why it does not change the DiT's cost): the frames come from
# the committed MetaWorld dataset (64×64, upsampled to 224×224); the VAE is the fixture's tiny
# Wan2.2 VAE (dim 8 instead of 160: the same 16× spatial / 4× temporal downsampling and z_dim 48,
# so the same latent shape; the real VAE encoder's cost is separate, frozen and grad-free); the
# text context is the deterministic stand-in at umT5's shape [128, 4096]; the targets are the
# tiny DINOv3's (d_z = 64 instead of 768: the alignment head is 1024 × 64 instead of 1024 × 768,
# 0.7 M weights fewer of ~0.5 B). Targets:
#   robust-wam extract-targets --dataset tests/fixtures/datasets/mw-v30-image \
#     --teacher tests/fixtures/dinov3/tiny_a --out runs/targets/mw-v30-image
# Relative paths below are relative to this file's directory (configs/), not the working
# directory; a hub id (org/name[@rev]) works for model.checkpoint, model.vae and data.dataset.
name: robust_fastwam_libero_2layer
model:
  family: fastwam
  config: fastwam_libero_2layer.yaml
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
  image_size: [224, 224]
  action_video_freq_ratio: 4
  text:
    kind: stand_in
  text_len: 128
  prefetch: 1
robust:
  t_f: 8
  cameras: [observation.images.corner, observation.images.gripper]
  frame_stride: 4
  d_z: 64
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
  batch_size: 1
  grad_accum: 1
  steps: 4
  seed: 0
  log_every: 1
  save_every: 1000
  eval_every: 0
  output_dir: ../runs/scale_2layer
  device: cpu
