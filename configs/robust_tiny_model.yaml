# The tiny FastWAM config of the reference fixtures (configs/fastwam_tiny.yaml) with the
# MetaWorld fixture datasets' widths: 4 action dims, 18 proprio dims. Random-initialised (debug only).
video_dit_config:
  has_image_input: false
  patch_size: [1, 2, 2]
  in_dim: 48
  hidden_dim: 64
  ffn_dim: 128
  freq_dim: 32
  text_dim: 32
  out_dim: 48
  num_heads: 2
  attn_head_dim: 24
  num_layers: 2
  eps: 1.0e-6
  seperated_timestep: true
  require_clip_embedding: false
  require_vae_embedding: false
  fuse_vae_embedding_in_latents: true
  use_gradient_checkpointing: false
  video_attention_mask_mode: first_frame_causal
  action_conditioned: false
  action_dim: 4
action_dit_config:
  action_dim: 4
  hidden_dim: 32
  ffn_dim: 64
  num_heads: 2
  attn_head_dim: 24
  num_layers: 2
  text_dim: 32
  freq_dim: 32
  eps: 1.0e-6
  use_gradient_checkpointing: false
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
action_horizon: 8
num_inference_steps: 10
temporal_downsample_factor: 4
