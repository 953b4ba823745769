//! Scaled dot-product attention with the mask passed as a value.
//!
//! The softmax is the differentiable `candle_nn::ops::softmax` (max-subtract, exp, sum, div), so
//! gradients flow to q, k and v.

use candle_core::{DType, Result, Tensor, D};

/// The additive value used for disallowed (masked-out) positions.
pub const MASKED: f64 = -1e9;

/// Turn a boolean "may attend" mask (uint8/bool-like, nonzero = allowed) into an additive mask:
/// 0 where allowed, [`MASKED`] elsewhere.
///
/// # Shapes
/// any shape → same shape, `dtype`.
pub fn mask_to_additive(allowed: &Tensor, dtype: DType) -> Result<Tensor> {
    mask_to_bias(allowed, MASKED, dtype)
}

/// `(1 − m)·bias` from a 0/1 mask of any dtype (nonzero = allowed): 0 where allowed, `bias`
/// elsewhere (GE-Act's text padding: −10000).
pub fn mask_to_bias(allowed: &Tensor, bias: f64, dtype: DType) -> Result<Tensor> {
    let allowed = allowed
        .to_dtype(DType::F32)?
        .ne(0f64)?
        .to_dtype(DType::F32)?;
    ((allowed - 1.0)? * (-bias))?.to_dtype(dtype)
}

/// Split heads.
///
/// # Shapes
/// `xs [B, S, nh·dh]` → `[B, nh, S, dh]` (contiguous).
pub fn split_heads(xs: &Tensor, num_heads: usize) -> Result<Tensor> {
    let (b, s, a) = xs.dims3()?;
    xs.reshape((b, s, num_heads, a / num_heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// Merge heads.
///
/// # Shapes
/// `xs [B, nh, S, dh]` → `[B, S, nh·dh]`.
pub fn merge_heads(xs: &Tensor) -> Result<Tensor> {
    let (b, nh, s, dh) = xs.dims4()?;
    xs.transpose(1, 2)?.reshape((b, s, nh * dh))
}

/// `softmax(q kᵀ / sqrt(dh) + mask) v`, PyTorch SDPA semantics without dropout.
///
/// # Shapes
/// `q [B, nh, Sq, dh]`, `k, v [B, nh, Sk, dh]`, `mask` additive and broadcastable to
/// `[B, nh, Sq, Sk]` → `[B, nh, Sq, dh]`.
pub fn scaled_dot_product_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let dh = q.dim(D::Minus1)?;
    let scale = 1.0 / (dh as f64).sqrt();
    let scores = (q.matmul(&k.t()?.contiguous()?)? * scale)?; // [B, nh, Sq, Sk]
    let scores = match mask {
        Some(m) => scores.broadcast_add(m)?,
        None => scores,
    };
    let probs = candle_nn::ops::softmax(&scores, D::Minus1)?;
    probs.matmul(v)
}

/// Multi-head attention on packed heads: split `nh` heads, [`scaled_dot_product_attention`],
/// merge.
///
/// # Shapes
/// `q [B, Sq, nh·dh]`, `k, v [B, Sk, nh·dh]`, `mask` additive, broadcastable to
/// `[B, nh, Sq, Sk]` → `[B, Sq, nh·dh]`.
pub fn multi_head_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    num_heads: usize,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let o = scaled_dot_product_attention(
        &split_heads(q, num_heads)?,
        &split_heads(k, num_heads)?,
        &split_heads(v, num_heads)?,
        mask,
    )?;
    merge_heads(&o)
}
