# The larger CPU benchmark config of benches/fastwam.rs (random weights, debug/bench only):
# Dv=512, Da=256, 4 heads × 128 (A=512), ffn 2048/1024, text 512, freq 256, 4 layers, 8 proprio
# dims, 7 action dims; the bench feeds it the LIBERO clip geometry (latents [B,48,3,14,28] →
# Sv=294 tokens, T=32 actions, 128 text tokens + 1 proprio token).
video_dit_config:
  has_image_input: false
  patch_size: [1, 2, 2]
  in_dim: 48
  hidden_dim: 512
  ffn_dim: 2048
  freq_dim: 256
  text_dim: 512
  out_dim: 48
  num_heads: 4
  attn_head_dim: 128
  num_layers: 4
  eps: 1.0e-6
  seperated_timestep: true
  require_clip_embedding: false
  require_vae_embedding: false
  fuse_vae_embedding_in_latents: true
  use_gradient_checkpointing: false
  video_attention_mask_mode: first_frame_causal
  action_conditioned: false
  action_dim: 7
action_dit_config:
  action_dim: 7
  hidden_dim: 256
  ffn_dim: 1024
  num_heads: 4
  attn_head_dim: 128
  num_layers: 4
  text_dim: 512
  freq_dim: 256
  eps: 1.0e-6
  use_gradient_checkpointing: false
proprio_dim: 8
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
action_horizon: 32
num_inference_steps: 10
temporal_downsample_factor: 4
