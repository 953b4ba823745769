//! The Mixture-of-Transformers joint layer (`mot.py::MoT`): per layer, each expert computes its
//! own q/k/v with its own weights, one attention runs over the concatenated sequence (video first,
//! then the action stream) under the joint mask, and each expert finishes its own block.
//!
//! The mask is a value ([`JointMask`]), so the uncond / joint / IDM variants are config changes.

use candle_core::{DType, Device, Result, Tensor};

use super::block::DitBlock;
use super::config::{ActionVideoVisibility, VideoMaskMode};
use super::video_dit::StreamState;
use crate::nn::{mask_to_additive, multi_head_attention};

/// A boolean "may attend" mask over the joint sequence `[video (Sv) ; action stream (Sa)]`,
/// rows = queries, columns = keys.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JointMask {
    /// Sequence length N = Sv + Sa.
    pub n: usize,
    /// Row-major `[N, N]`, 1 = allowed.
    pub allowed: Vec<u8>,
}

impl JointMask {
    /// FastWAM's `_build_mot_attention_mask`: the video block from `video_mode`
    /// (`first_frame_causal`: frame-0 rows see only frame 0), video rows never see the action
    /// stream, action-stream rows see the video tokens allowed by `action_sees` and every
    /// action-stream token.
    pub fn fastwam(
        sv: usize,
        tokens_per_frame: usize,
        sa: usize,
        video_mode: VideoMaskMode,
        action_sees: ActionVideoVisibility,
    ) -> Self {
        let n = sv + sa;
        let mut allowed = vec![0u8; n * n];
        let frame = |i: usize| i / tokens_per_frame.max(1);
        for r in 0..sv {
            for c in 0..sv {
                let ok = match video_mode {
                    VideoMaskMode::Bidirectional => true,
                    VideoMaskMode::FirstFrameCausal => frame(r) != 0 || frame(c) == 0,
                    VideoMaskMode::PerFrameCausal => frame(c) <= frame(r),
                };
                allowed[r * n + c] = ok as u8;
            }
        }
        for r in sv..n {
            for c in 0..n {
                let ok = if c >= sv {
                    true
                } else {
                    match action_sees {
                        ActionVideoVisibility::FirstFrame => frame(c) == 0,
                        ActionVideoVisibility::AllFrames => true,
                    }
                };
                allowed[r * n + c] = ok as u8;
            }
        }
        Self { n, allowed }
    }

    /// True if every entry is allowed (then no mask tensor is needed).
    pub fn all_allowed(&self) -> bool {
        self.allowed.iter().all(|&a| a != 0)
    }

    /// The boolean mask as a uint8 tensor `[N, N]`.
    pub fn to_tensor(&self, dev: &Device) -> Result<Tensor> {
        Tensor::from_vec(self.allowed.clone(), (self.n, self.n), dev)
    }

    /// The additive mask `[1, 1, N, N]` (0 allowed, −1e9 masked).
    pub fn additive(&self, dtype: DType, dev: &Device) -> Result<Tensor> {
        mask_to_additive(&self.to_tensor(dev)?, dtype)?.reshape((1, 1, self.n, self.n))
    }
}

/// What one joint layer exposes for debugging / parity.
#[derive(Debug, Clone)]
pub struct LayerTrace {
    /// `[B, N, A]` joint queries (after RMSNorm + RoPE), video first.
    pub q_cat: Tensor,
    /// `[B, N, A]` joint keys.
    pub k_cat: Tensor,
    /// `[B, N, A]` joint values.
    pub v_cat: Tensor,
    /// `[B, N, A]` joint attention output before the o-projections.
    pub mixed_attn: Tensor,
}

/// One MoT layer over both streams, in place.
///
/// # Shapes
/// `video.xs [B, Sv, Dv]`, `action.xs [B, Sa, Da]`, `mask` additive `[1, 1, Sv+Sa, Sv+Sa]`,
/// context masks additive `[B, 1, 1, L']`.
#[allow(clippy::too_many_arguments)]
pub fn joint_layer(
    vblock: &DitBlock,
    ablock: &DitBlock,
    video: &mut StreamState,
    action: &mut StreamState,
    mask: Option<&Tensor>,
    ctx_mask: Option<&Tensor>,
    num_heads: usize,
    keep_trace: bool,
) -> Result<Option<LayerTrace>> {
    let mv = vblock.modulation(&video.t_mod)?;
    let ma = ablock.modulation(&action.t_mod)?;
    let qv = vblock.qkv(&video.xs, &mv, &video.rope)?;
    let qa = ablock.qkv(&action.xs, &ma, &action.rope)?;
    let sv = video.xs.dim(1)?;
    let sa = action.xs.dim(1)?;
    let q = Tensor::cat(&[&qv.q, &qa.q], 1)?; // [B, N, A]
    let k = Tensor::cat(&[&qv.k, &qa.k], 1)?;
    let v = Tensor::cat(&[&qv.v, &qa.v], 1)?;
    let o = multi_head_attention(&q, &k, &v, num_heads, mask)?; // [B, N, A]
    let ov = o.narrow(1, 0, sv)?;
    let oa = o.narrow(1, sv, sa)?;
    video.xs = vblock.post_attention(&video.xs, &ov, &mv, &video.ctx, ctx_mask)?;
    action.xs = ablock.post_attention(&action.xs, &oa, &ma, &action.ctx, ctx_mask)?;
    Ok(keep_trace.then_some(LayerTrace {
        q_cat: q,
        k_cat: k,
        v_cat: v,
        mixed_attn: o,
    }))
}

/// One video-only layer (cache prefill, `prefill_video_cache`): self-attention among the video
/// tokens with `mask`; returns the layer's `(k, v)` after RMSNorm + RoPE, `[B, Sv, A]` each.
pub fn video_only_layer(
    vblock: &DitBlock,
    video: &mut StreamState,
    mask: Option<&Tensor>,
    ctx_mask: Option<&Tensor>,
    num_heads: usize,
) -> Result<(Tensor, Tensor)> {
    let mv = vblock.modulation(&video.t_mod)?;
    let qv = vblock.qkv(&video.xs, &mv, &video.rope)?;
    let o = multi_head_attention(&qv.q, &qv.k, &qv.v, num_heads, mask)?; // [B, Sv, A]
    video.xs = vblock.post_attention(&video.xs, &o, &mv, &video.ctx, ctx_mask)?;
    Ok((qv.k, qv.v))
}

/// One action-stream layer against cached video keys/values
/// (`forward_action_with_video_cache`): queries are the action stream only, keys/values are
/// `[k_video; k_action]`.
///
/// The context's cross-attention keys/values come precomputed (`cross_kv`, see
/// [`DitBlock::cross_kv`]): they are the same at every sampler step.
///
/// # Shapes
/// `action.xs [B, Sa, Da]`, `k_video, v_video [B or 1, S1, A]`, `cross_kv [B, L', A]` each,
/// `mask` additive `[1, 1, Sa, S1+Sa]` or None.
#[allow(clippy::too_many_arguments)]
pub fn action_cached_layer(
    ablock: &DitBlock,
    action: &mut StreamState,
    k_video: &Tensor,
    v_video: &Tensor,
    cross_kv: &(Tensor, Tensor),
    mask: Option<&Tensor>,
    ctx_mask: Option<&Tensor>,
    num_heads: usize,
) -> Result<()> {
    let ma = ablock.modulation(&action.t_mod)?;
    let qa = ablock.qkv(&action.xs, &ma, &action.rope)?;
    let b = action.xs.dim(0)?;
    let (_, s1, a) = k_video.dims3()?;
    let kv = k_video.broadcast_as((b, s1, a))?;
    let vv = v_video.broadcast_as((b, s1, a))?;
    let k = Tensor::cat(&[&kv, &qa.k], 1)?;
    let v = Tensor::cat(&[&vv, &qa.v], 1)?;
    let o = multi_head_attention(&qa.q, &k, &v, num_heads, mask)?; // [B, Sa, A]
    action.xs = ablock.post_attention_kv(&action.xs, &o, &ma, cross_kv, ctx_mask)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncond_mask_blocks() {
        // 2 frames of 2 tokens, 2 action tokens
        let m = JointMask::fastwam(
            4,
            2,
            2,
            VideoMaskMode::FirstFrameCausal,
            ActionVideoVisibility::FirstFrame,
        );
        let rows: Vec<&[u8]> = m.allowed.chunks(6).collect();
        assert_eq!(rows[0], &[1, 1, 0, 0, 0, 0]);
        assert_eq!(rows[2], &[1, 1, 1, 1, 0, 0]);
        assert_eq!(rows[4], &[1, 1, 0, 0, 1, 1]);
    }
}
