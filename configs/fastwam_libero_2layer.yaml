# The real-width, reduced-depth FastWAM of docs/scale.md: configs/fastwam_libero.yaml at full
# width (Dv 3072, Da 1024, 24 heads × 128, ffn 14336/4096, text 4096, freq 256) with 2 of its 30
# layers and gradient checkpointing on, random-initialised (no checkpoint: memory and time
# measurements only). The action and proprio widths are the MetaWorld fixture dataset's (4 and
# 18, instead of LIBERO's 7 and 8: +35 k weights net in the action/proprio encoders and the
# action head, noise at this size).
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
  num_layers: 2
  eps: 1.0e-6
  seperated_timestep: true
  require_clip_embedding: false
  require_vae_embedding: false
  fuse_vae_embedding_in_latents: true
  use_gradient_checkpointing: true
  video_attention_mask_mode: first_frame_causal
  action_conditioned: false
  action_dim: 4
action_dit_config:
  action_dim: 4
  hidden_dim: 1024
  ffn_dim: 4096
  num_heads: 24
  attn_head_dim: 128
  num_layers: 2
  text_dim: 4096
  freq_dim: 256
  eps: 1.0e-6
  use_gradient_checkpointing: true
proprio_dim: 18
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
