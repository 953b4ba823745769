# GE-Act on LIBERO (AgibotTech/Genie-Envisioner 7e007c7,
# configs/ltx_model/libero/action_model_libero.yaml; shared/geact/ARCHITECTURE.md §0, §11):
# the LTX-Video 2B DiT (D 2048 = 32 × 64, 28 layers, cross-view attention on blocks 0, 3, …, 27)
# plus the 160 M action expert (Da 512 = 16 × 32), 2 views (image, wrist_image) at 256² →
# 8 × 8 latents, 4 memory frames + the 9-frame future clip (2 latent frames), 36 actions of
# [a (7) ; s (8)] = 15 channels behind the state token, T5-v1.1-XXL text (128 tokens).
# 2,112,367,247 parameters in 1429 tensors (tests/geact_parity.rs checks the key list).
dit:
  in_channels: 128
  out_channels: 128
  num_attention_heads: 32
  attention_head_dim: 64
  num_layers: 28
  caption_channels: 4096
  cross_attention_dim: 2048
  norm_eps: 1.0e-6
  max_view: 3
  # the action-expert settings real config.json files omit (§13)
  action_in_channels: 15
  action_out_channels: 15
  action_num_attention_heads: 16
  action_attention_head_dim: 32
n_previous: 4
chunk: 9
action_chunk: 36
action_dim: 7
add_state: true
noise_to_first_frame: 0.01
caption_dropout_p: 0.0
num_inference_steps: 10
text_len: 128
latent_grid: [8, 8]
num_views: 2
# the reference trains with gradient checkpointing (recompute every block in the backward)
gradient_checkpointing: true
