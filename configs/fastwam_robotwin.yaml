# FastWAM RoboTwin 2.0 uncond recipe (reference yuantianyuan01/FastWAM@45d8e14,
# configs/task/robotwin_uncond_3cam_384_1e-4.yaml = configs/model/fastwam.yaml +
# configs/data/robotwin.yaml): the same Wan2.2-TI2V-5B video expert and 1 B action expert as
# LIBERO (configs/fastwam_libero.yaml), with the bimanual widths of configs/data/robotwin.yaml:
# action_output_dim 14 and proprio_output_dim 14 (two arms: 6 joints + 1 gripper each).
# Clip: num_frames 33, action_video_freq_ratio 4 → 32 actions, 9 video frames, 3 latent frames.
# The reference's RoboTwin data side (not part of this model config): cameras cam_high,
# cam_left_wrist, cam_right_wrist (raw 480×640, resized to 240×320), laid out by
# concat_multi_camera "robotwin" (cam_high at 256×320 above the two wrists at 128×160 side by
# side → 384×320), z-score normalisation of actions and state.
video_dit_config:
  has_image_input: false
  patch_size: [1, 2, 2]
  in_dim: 48
  hidden_dim: 3072
  ffn_dim: 14336
  freq_dim: 256
  text_dim: 4096
  out_dim: 48
  num_heads: 24
  attn_head_dim: 128
  num_layers: 30
  eps: 1.0e-6
  seperated_timestep: true
  require_clip_embedding: false
  require_vae_embedding: false
  fuse_vae_embedding_in_latents: true
  use_gradient_checkpointing: false
  video_attention_mask_mode: first_frame_causal
  action_conditioned: false
  action_dim: 14
action_dit_config:
  action_dim: 14
  hidden_dim: 1024
  ffn_dim: 4096
  num_heads: 24
  attn_head_dim: 128
  num_layers: 30
  text_dim: 4096
  freq_dim: 256
  eps: 1.0e-6
  use_gradient_checkpointing: false
proprio_dim: 14
schedulers_and_loss:
  video_train_shift: 5.0
  video_infer_shift: 5.0
  video_num_train_timesteps: 1000
  action_train_shift: 5.0
  action_infer_shift: 5.0
  action_num_train_timesteps: 1000
  loss_lambda_video: 1.0
  loss_lambda_action: 1.0
action_sees_video: first_frame
# 33 raw steps per clip -> 32 actions, 9 video frames (every 4th) -> 3 latent frames
action_horizon: 32
num_inference_steps: 10
temporal_downsample_factor: 4
