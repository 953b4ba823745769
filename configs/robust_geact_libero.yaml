# Robust-WAM on GE-Act-LIBERO at real scale (shared/geact/ARCHITECTURE.md §0, §11, §12, §15):
# the LTX-Video DiT + action expert of configs/geact_libero.yaml, 2 views (image, wrist_image)
# at 256² (8 × 8 latents each), 4 memory frames, T = 36 action rows [a (7) ; s (8)] behind the
# state token, T5-v1.1-XXL text (128 tokens, `encode-text --encoder t5`), q01/q99
# normalisation with the reference's statistics file; the paper's K = T_f × C = 8 × 2 = 16
# queries at τ_j = 4j (Δ = 4 = action_chunk / chunk) and DINOv3 ViT-B/16 targets (d_z = 768).
# GE-Act's recipe: AdamW lr 5e-5, betas (0.9, 0.95), wd 1e-5, constant after 1000 warm-up
# steps (min_lr_ratio 1.0), clip 1.0, bf16, batch 16, seed 42.
# The dataset is openpi's LeRobot conversion of LIBERO (keys image, wrist_image, state,
# actions), as the reference trains on it.
# Relative paths below are relative to this file's directory (configs/), not the working
# directory; a hub id works for model.checkpoint (org/name[@rev][:subfolder]), model.vae
# (e.g. Lightricks/LTX-Video:vae) and data.dataset.
name: robust_geact_libero
model:
  family: geact
  config: geact_libero.yaml
  # a GE-Act LIBERO transformer directory (config.json + diffusion_pytorch_model.safetensors)
  checkpoint: ../checkpoints/geact_libero/transformer
  vae: Lightricks/LTX-Video:vae
  dtype: bf16
data:
  dataset: ../data/libero_openpi_lerobot
  targets: ../runs/targets/libero_openpi
  action_key: actions
  state_key: state
  video_cameras: [image, wrist_image]
  image_size: [256, 256]
  action_video_freq_ratio: 4
  text:
    kind: t5_cache
    dir: ../data/libero_openpi_lerobot/t5_embeds
  text_len: 128
  # the reference's q01/q99 statistics (configs/ltx_model/libero/libero_all.json)
  stats: ../checkpoints/geact_libero/libero_all.json
robust:
  t_f: 8
  cameras: [image, wrist_image]
  frame_stride: 4
  d_z: 768
  lambda_align: 0.1
  ablation: none
optim:
  lr: 5.0e-5
  betas: [0.9, 0.95]
  eps: 1.0e-8
  weight_decay: 1.0e-5
  warmup_steps: 1000
  min_lr_ratio: 1.0
  grad_clip: 1.0
train:
  batch_size: 16
  grad_accum: 1
  steps: 30000
  seed: 42
  log_every: 50
  save_every: 2000
  eval_every: 0
  output_dir: ../runs/robust_geact_libero
  device: cuda
