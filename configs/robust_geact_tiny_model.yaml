# A tiny GE-Act (the fixture DiT's widths: D 32 = 2 × 16, Da 16 = 2 × 8, 4 layers) with the
# MetaWorld fixture datasets' widths: rows [a (4) ; s (18)] = 22 channels, the tiny LTX VAE's
# 16 latent channels (tests/fixtures/geact/vae), 2 views at 64² → 2 × 2 latents, 2 memory
# frames, 8 actions, 8 text tokens of width 32 (the stand-in, or the T5 states of the tiny T5
# of tests/fixtures/t5/tiny: `encode-text --encoder t5 --context-len 8`). Random-initialised
# (debug only).
dit:
  in_channels: 16
  out_channels: 16
  num_attention_heads: 2
  attention_head_dim: 16
  num_layers: 4
  caption_channels: 32
  cross_attention_dim: 32
  action_in_channels: 22
  action_out_channels: 22
  action_num_attention_heads: 2
  action_attention_head_dim: 8
n_previous: 2
chunk: 9
action_chunk: 8
action_dim: 4
noise_to_first_frame: 0.01
text_len: 8
latent_grid: [2, 2]
num_views: 2
