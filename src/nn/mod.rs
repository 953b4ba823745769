//! Small differentiable building blocks shared by every model family.
//!
//! Everything here is written in explicit tensor math (no fused candle kernels such as
//! `candle_nn::ops::rms_norm` or `rotary_emb::rope`, which have no backward pass), so a model
//! built from these blocks receives a gradient on every trainable tensor.
//!
//! - [`Linear`]: a dense layer that flattens leading dims into one GEMM.
//! - [`norm`]: RMSNorm and LayerNorm.
//! - [`rope`]: rotary position factors from explicit positions, interleaved-pair application.
//! - [`attention`]: scaled dot-product attention with the mask passed as a value.
//! - [`embed`]: the sinusoidal timestep embedding.
//! - [`gelu`]: the tanh-approximation GELU with a fused backward (CPU f32).
//! - [`conv`]: the frozen VAEs' 3-D convolution (CPU im2col + GEMM, per-tap conv2d elsewhere).
//! - [`kernels`]: where every CPU fast kernel is chosen over its device-generic path, and the
//!   switch that forces the generic path (`ROBUST_WAM_GENERIC_KERNELS=1`).

pub mod attention;
pub mod conv;
pub mod embed;
pub mod gelu;
pub mod kernels;
pub mod linear;
pub mod norm;
pub mod rope;

pub use attention::{
    mask_to_additive, merge_heads, multi_head_attention, scaled_dot_product_attention, split_heads,
};
pub use embed::sinusoidal_embedding;
pub use gelu::gelu_tanh;
pub use linear::Linear;
pub use norm::{layer_norm, rms_norm};
pub use rope::RopeFactors;
