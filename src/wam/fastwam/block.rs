//! The Wan `DiTBlock` shared by both experts, split the way the MoT runs it: the self-attention
//! inputs (`q, k, v` after RMSNorm + RoPE) and, given the joint attention output, the rest of the
//! block (o-projection with gate, cross-attention to the context, modulated FFN).
//!
//! Keys under `blocks.{i}.`: `modulation [1,6,D]`, `self_attn.{q,k,v,o,norm_q,norm_k}`,
//! `cross_attn.{q,k,v,o,norm_q,norm_k}`, `norm3.{weight,bias}`, `ffn.0`, `ffn.2`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::nn::{gelu_tanh, layer_norm, multi_head_attention, rms_norm, Linear, RopeFactors};

/// adaLN parameters for consecutive token groups: group `g` covers `len_g` tokens and carries
/// `[B, n, D]` rows (n = 6 for blocks, 2 for the video head). The video stream has two groups
/// (frame 0 at timestep 0, the rest at the sample's timestep); the action stream has one.
#[derive(Debug, Clone)]
pub struct GroupedMod {
    groups: Vec<(usize, Tensor)>,
}

impl GroupedMod {
    /// # Shapes
    /// each group `(tokens, [B, n, D])`.
    pub fn new(groups: Vec<(usize, Tensor)>) -> Self {
        Self {
            groups: groups.into_iter().filter(|(n, _)| *n > 0).collect(),
        }
    }

    /// The groups `(tokens, [B, n, D])`.
    pub fn groups(&self) -> &[(usize, Tensor)] {
        &self.groups
    }

    /// Total number of tokens covered.
    pub fn tokens(&self) -> usize {
        self.groups.iter().map(|(n, _)| n).sum()
    }

    /// Add a parameter `[1, n, D]` to every group (`block.modulation + t_mod`).
    pub fn add_param(&self, p: &Tensor) -> Result<Self> {
        let groups = self
            .groups
            .iter()
            .map(|(n, m)| Ok((*n, m.broadcast_add(p)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { groups })
    }

    fn per_group<F>(&self, xs: &Tensor, f: F) -> Result<Tensor>
    where
        F: Fn(&Tensor, &Tensor) -> Result<Tensor>,
    {
        if self.groups.len() == 1 {
            return f(xs, &self.groups[0].1);
        }
        let mut outs = Vec::with_capacity(self.groups.len());
        let mut start = 0;
        for (n, m) in &self.groups {
            outs.push(f(&xs.narrow(1, start, *n)?, m)?);
            start += n;
        }
        Tensor::cat(&outs, 1)
    }

    /// `x ⊙ (1 + m[scale]) + m[shift]` per group.
    ///
    /// # Shapes
    /// `xs [B, S, D]` → `[B, S, D]`.
    pub fn modulate(&self, xs: &Tensor, shift: usize, scale: usize) -> Result<Tensor> {
        self.per_group(xs, |x, m| {
            let sh = m.narrow(1, shift, 1)?; // [B, 1, D]
            let sc = (m.narrow(1, scale, 1)? + 1.0)?;
            x.broadcast_mul(&sc)?.broadcast_add(&sh)
        })
    }

    /// `x ⊙ m[gate]` per group.
    ///
    /// # Shapes
    /// `xs [B, S, D]` → `[B, S, D]`.
    pub fn gate(&self, xs: &Tensor, gate: usize) -> Result<Tensor> {
        self.per_group(xs, |x, m| x.broadcast_mul(&m.narrow(1, gate, 1)?))
    }
}

/// `SelfAttention` / `CrossAttention` parameters: q/k/v `D→A`, o `A→D`, RMSNorm over all of A.
#[derive(Debug, Clone)]
pub struct AttnParams {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    norm_q: Tensor,
    norm_k: Tensor,
}

impl AttnParams {
    fn new(vb: VarBuilder, dim: usize, attn_dim: usize) -> Result<Self> {
        Ok(Self {
            q: Linear::new(vb.pp("q"), dim, attn_dim, true)?,
            k: Linear::new(vb.pp("k"), dim, attn_dim, true)?,
            v: Linear::new(vb.pp("v"), dim, attn_dim, true)?,
            o: Linear::new(vb.pp("o"), attn_dim, dim, true)?,
            norm_q: vb.pp("norm_q").get(attn_dim, "weight")?,
            norm_k: vb.pp("norm_k").get(attn_dim, "weight")?,
        })
    }
}

/// Self-attention inputs of one expert in one layer.
#[derive(Debug, Clone)]
pub struct QkvOut {
    /// `[B, S, A]` after RMSNorm + RoPE.
    pub q: Tensor,
    /// `[B, S, A]` after RMSNorm + RoPE.
    pub k: Tensor,
    /// `[B, S, A]`.
    pub v: Tensor,
}

/// One Wan `DiTBlock`.
#[derive(Debug, Clone)]
pub struct DitBlock {
    self_attn: AttnParams,
    cross_attn: AttnParams,
    norm3_w: Tensor,
    norm3_b: Tensor,
    ffn0: Linear,
    ffn2: Linear,
    modulation: Tensor,
    num_heads: usize,
    eps: f64,
}

impl DitBlock {
    /// Read `blocks.{i}` under `vb` for width `dim`, attention width `attn_dim`.
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        attn_dim: usize,
        ffn_dim: usize,
        num_heads: usize,
        eps: f64,
    ) -> Result<Self> {
        Ok(Self {
            self_attn: AttnParams::new(vb.pp("self_attn"), dim, attn_dim)?,
            cross_attn: AttnParams::new(vb.pp("cross_attn"), dim, attn_dim)?,
            norm3_w: vb.pp("norm3").get(dim, "weight")?,
            norm3_b: vb.pp("norm3").get(dim, "bias")?,
            ffn0: Linear::new(vb.pp("ffn.0"), dim, ffn_dim, true)?,
            ffn2: Linear::new(vb.pp("ffn.2"), ffn_dim, dim, true)?,
            modulation: vb.get((1, 6, dim), "modulation")?,
            num_heads,
            eps,
        })
    }

    /// `block.modulation + t_mod` for this block.
    pub fn modulation(&self, t_mod: &GroupedMod) -> Result<GroupedMod> {
        t_mod.add_param(&self.modulation)
    }

    /// Self-attention inputs: `a = modulate(norm1(x), shift_msa, scale_msa)`,
    /// `q = rope(norm_q(q(a)))`, `k = rope(norm_k(k(a)))`, `v = v(a)`.
    ///
    /// # Shapes
    /// `xs [B, S, D]`, `m` groups `[B, 6, D]`, `rope` S tokens → q/k/v `[B, S, A]`.
    pub fn qkv(&self, xs: &Tensor, m: &GroupedMod, rope: &RopeFactors) -> Result<QkvOut> {
        let a = m.modulate(&layer_norm(xs, None, None, self.eps)?, 0, 1)?; // [B, S, D]
        let p = &self.self_attn;
        let q = rms_norm(&p.q.forward(&a)?, Some(&p.norm_q), self.eps)?;
        let k = rms_norm(&p.k.forward(&a)?, Some(&p.norm_k), self.eps)?;
        let v = p.v.forward(&a)?;
        Ok(QkvOut {
            q: rope.apply(&q, self.num_heads)?,
            k: rope.apply(&k, self.num_heads)?,
            v,
        })
    }

    /// Cross-attention keys/values of a context: `(norm_k(k(ctx)), v(ctx))`. They depend only on
    /// the context, so the sampler computes them once for all steps.
    ///
    /// # Shapes
    /// `ctx [B, L', D]` → `([B, L', A], [B, L', A])`.
    pub fn cross_kv(&self, ctx: &Tensor) -> Result<(Tensor, Tensor)> {
        let c = &self.cross_attn;
        let k = rms_norm(&c.k.forward(ctx)?, Some(&c.norm_k), self.eps)?;
        Ok((k, c.v.forward(ctx)?))
    }

    /// The rest of the block after the (joint) self-attention:
    /// `x += gate_msa ⊙ o(attn)`, `x += cross_o(Attn(norm_q(q(norm3 x)), norm_k(k ctx), v ctx))`,
    /// `x += gate_mlp ⊙ ffn(modulate(norm2 x, shift_mlp, scale_mlp))`.
    ///
    /// # Shapes
    /// `xs [B, S, D]`, `attn [B, S, A]`, `ctx [B, L', D]`, `ctx_mask` additive `[B, 1, 1, L']`
    /// → `[B, S, D]`.
    pub fn post_attention(
        &self,
        xs: &Tensor,
        attn: &Tensor,
        m: &GroupedMod,
        ctx: &Tensor,
        ctx_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let kv = self.cross_kv(ctx)?;
        self.post_attention_kv(xs, attn, m, &kv, ctx_mask)
    }

    /// [`Self::post_attention`] with precomputed cross-attention keys/values
    /// ([`Self::cross_kv`]).
    ///
    /// # Shapes
    /// `xs [B, S, D]`, `attn [B, S, A]`, `cross_kv` `[B, L', A]` each → `[B, S, D]`.
    pub fn post_attention_kv(
        &self,
        xs: &Tensor,
        attn: &Tensor,
        m: &GroupedMod,
        cross_kv: &(Tensor, Tensor),
        ctx_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let xs = (xs + m.gate(&self.self_attn.o.forward(attn)?, 2)?)?;
        // cross-attention: no gate, no RoPE, affine norm3
        let c = &self.cross_attn;
        let xn = layer_norm(&xs, Some(&self.norm3_w), Some(&self.norm3_b), self.eps)?;
        let q = rms_norm(&c.q.forward(&xn)?, Some(&c.norm_q), self.eps)?;
        let (k, v) = cross_kv;
        let o = multi_head_attention(&q, k, v, self.num_heads, ctx_mask)?; // [B, S, A]
        let xs = (xs + c.o.forward(&o)?)?;
        // FFN
        let h = m.modulate(&layer_norm(&xs, None, None, self.eps)?, 3, 4)?;
        let h = self.ffn2.forward(&gelu_tanh(&self.ffn0.forward(&h)?)?)?;
        xs + m.gate(&h, 5)?
    }
}
