# The larger CPU benchmark config of benches/geact.rs (random weights, bench only): the real
# LIBERO GE-Act's shape at a few layers — D 512 = 8 × 64, Da 128 = 4 × 32 (the real head widths
# and the real D/Da = 4), 4 layers (cross-view self-attention on blocks 0 and 3), C 128 latent
# channels, T5-XXL-wide text (4096); 24.47 M parameters. The clip geometry is LIBERO's
# (configs/geact_libero.yaml): 2 views, 4 memory + 2 future latent frames on an 8 × 8 grid
# (384 tokens per view, 768 per sample), 36 actions of 15 channels behind the state token,
# 128 text tokens.
dit:
  in_channels: 128
  out_channels: 128
  num_attention_heads: 8
  attention_head_dim: 64
  num_layers: 4
  caption_channels: 4096
  cross_attention_dim: 512
  norm_eps: 1.0e-6
  max_view: 3
  action_in_channels: 15
  action_out_channels: 15
  action_num_attention_heads: 4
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
