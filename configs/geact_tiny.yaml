# The public tiny GE-Act of tests/fixtures/geact (D 32 = 2 × 16, Da 16 = 2 × 8, 4 layers,
# C 16, Ct 24, a 15 = 7 + 8), with LIBERO's recipe at a 2 × 3 latent grid, 2 memory frames and
# 8 actions: what the tests and the demo use.
dit:
  in_channels: 16
  out_channels: 16
  num_attention_heads: 2
  attention_head_dim: 16
  num_layers: 4
  caption_channels: 24
  cross_attention_dim: 32
  action_in_channels: 15
  action_out_channels: 15
  action_num_attention_heads: 2
  action_attention_head_dim: 8
n_previous: 2
chunk: 9
action_chunk: 8
action_dim: 7
noise_to_first_frame: 0.01
text_len: 6
latent_grid: [2, 3]
num_views: 2
