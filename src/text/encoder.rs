//! The umT5 encoder blocks, one struct per module of Wan's `WanTextEncoder`
//! (`wan/modules/t5.py`, vendored by FastWAM as `wan_video_text_encoder.py`).
//!
//! `vb.pp(..)` prefixes spell Wan's key names, so this file reads beside
//! `tests/fixtures/umt5/umt5_xxl_keys.txt`:
//!
//! ```text
//! token_embedding.weight                      [vocab, dim]
//! blocks.{i}.norm1.weight                     [dim]
//! blocks.{i}.attn.{q,k,v}.weight              [dim_attn, dim]
//! blocks.{i}.attn.o.weight                    [dim, dim_attn]
//! blocks.{i}.pos_embedding.embedding.weight   [num_buckets, num_heads]
//! blocks.{i}.norm2.weight                     [dim]
//! blocks.{i}.ffn.gate.0.weight                [dim_ffn, dim]   (GELU branch, HF wi_0)
//! blocks.{i}.ffn.fc1.weight                   [dim_ffn, dim]   (linear branch, HF wi_1)
//! blocks.{i}.ffn.fc2.weight                   [dim, dim_ffn]   (HF wo)
//! norm.weight                                 [dim]
//! ```
//!
//! What differs from candle-transformers' `t5.rs`: every block owns its relative-position bias
//! table, attention has no 1/√d scaling, the FFN is gated with the tanh GELU on `gate`, and the
//! RMSNorm has no mean subtraction. In bf16 the pass reproduces FastWAM's dtype choices
//! (ARCHITECTURE §4): RMSNorm statistics and softmax in f32, everything else rounded to bf16
//! after every elementwise op, as PyTorch does.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Embedding, Linear, VarBuilder};

use super::Umt5Config;

/// Bidirectional T5 relative-position bucket of `rel = key − query` (Wan's
/// `T5RelativeEmbedding._relative_position_bucket`), with the log computed in f32 as the
/// reference does.
pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_dist: usize) -> usize {
    let half = num_buckets / 2;
    let offset = if rel > 0 { half } else { 0 };
    let n = rel.unsigned_abs() as usize;
    let max_exact = half / 2;
    if n < max_exact {
        return offset + n;
    }
    // torch: log(n.float() / max_exact) / math.log(max_dist / max_exact) * (half - max_exact),
    // all in f32 (the Python double is cast to f32 by the tensor op), truncated by `.long()`.
    let ratio = (n as f32 / max_exact as f32).ln();
    let denom = (max_dist as f64 / max_exact as f64).ln() as f32;
    let large = max_exact + ((ratio / denom) * (half - max_exact) as f32) as usize;
    offset + large.min(half - 1)
}

/// The `[lq · lk]` bucket indices, row-major over (query i, key j), for `rel = j − i`.
fn bucket_table(lq: usize, lk: usize, num_buckets: usize, max_dist: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(lq * lk);
    for i in 0..lq {
        for j in 0..lk {
            let b = relative_position_bucket(j as i64 - i as i64, num_buckets, max_dist);
            out.push(b as u32);
        }
    }
    out
}

/// Round `xs` (held in f32) to `dtype` and back, as PyTorch stores every intermediate of a
/// bf16 elementwise chain. A no-op for f32.
fn round_to(xs: Tensor, dtype: DType) -> Result<Tensor> {
    if dtype == DType::F32 {
        Ok(xs)
    } else {
        xs.to_dtype(dtype)?.to_dtype(DType::F32)
    }
}

/// Wan's `GELU` (tanh approximation, `0.5x(1 + tanh(√(2/π)(x + 0.044715x³)))`), computed op by
/// op with PyTorch's rounding for the input dtype.
///
/// # Shapes
/// any → same.
fn gelu_tanh(xs: &Tensor) -> Result<Tensor> {
    let dt = xs.dtype();
    let x = xs.to_dtype(DType::F32)?;
    let cube = round_to(x.sqr()?.mul(&x)?, dt)?; // torch.pow(x, 3.0) → x·x·x
    let inner = round_to((cube * 0.044715)?, dt)?;
    let inner = round_to((&x + inner)?, dt)?;
    let inner = round_to((inner * (2.0f64 / std::f64::consts::PI).sqrt())?, dt)?;
    let t = round_to(inner.tanh()?, dt)?;
    let t = round_to((t + 1.0)?, dt)?;
    let half_x = round_to((x * 0.5)?, dt)?;
    (half_x * t)?.to_dtype(dt)
}

/// `T5LayerNorm`: `w · x · rsqrt(mean(x²) + eps)`, no mean subtraction, no bias. The statistic and
/// the normalizing multiply run in f32; the result is cast to the weight's dtype before `w`.
#[derive(Debug, Clone)]
struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get(dim, "weight")?,
            eps,
        })
    }

    /// # Shapes
    /// `xs [b, l, d]` → `[b, l, d]`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let x = xs.to_dtype(DType::F32)?;
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?; // [b, l, 1]
        let inv = (ms + self.eps)?.sqrt()?.recip()?;
        let normed = x.broadcast_mul(&inv)?.to_dtype(self.weight.dtype())?;
        normed.broadcast_mul(&self.weight)
    }
}

/// One block's own relative-position bias table `E_i [num_buckets, num_heads]`
/// (`blocks.{i}.pos_embedding.embedding.weight`).
#[derive(Debug, Clone)]
struct RelativeBias {
    table: Tensor,
    num_buckets: usize,
    max_dist: usize,
}

impl RelativeBias {
    fn new(cfg: &Umt5Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            table: vb
                .pp("embedding")
                .get((cfg.num_buckets, cfg.num_heads), "weight")?,
            num_buckets: cfg.num_buckets,
            max_dist: cfg.max_dist,
        })
    }

    /// `E_i[bucket(j − i)]`, indexed by key position minus query position.
    ///
    /// # Shapes
    /// → `[1, num_heads, lq, lk]`.
    fn forward(&self, lq: usize, lk: usize) -> Result<Tensor> {
        let buckets = bucket_table(lq, lk, self.num_buckets, self.max_dist);
        let idx = Tensor::from_vec(buckets, lq * lk, self.table.device())?;
        let h = self.table.dim(1)?;
        self.table
            .index_select(&idx, 0)? // [lq·lk, h]
            .reshape((lq, lk, h))?
            .permute((2, 0, 1))? // [h, lq, lk]
            .unsqueeze(0)?
            .contiguous()
    }
}

/// `T5Attention` (self-attention only): no 1/√d scaling, additive bias, key mask.
#[derive(Debug, Clone)]
struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    num_heads: usize,
    head_dim: usize,
}

fn linear(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::new(vb.get((out_dim, in_dim), "weight")?, None))
}

impl Attention {
    fn new(cfg: &Umt5Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear(cfg.dim, cfg.dim_attn, vb.pp("q"))?,
            k: linear(cfg.dim, cfg.dim_attn, vb.pp("k"))?,
            v: linear(cfg.dim, cfg.dim_attn, vb.pp("v"))?,
            o: linear(cfg.dim_attn, cfg.dim, vb.pp("o"))?,
            num_heads: cfg.num_heads,
            head_dim: cfg.head_dim(),
        })
    }

    /// # Shapes
    /// `xs [b, l, dim]`, `bias [b or 1, h, l, l]` (position bias with masked keys already
    /// replaced by `finfo.min`) → `[b, l, dim]`.
    fn forward(&self, xs: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let (b, l, _) = xs.dims3()?;
        let (h, c) = (self.num_heads, self.head_dim);
        let split = |t: Tensor| -> Result<Tensor> {
            t.reshape((b, l, h, c))?.transpose(1, 2)?.contiguous() // [b, h, l, c]
        };
        let q = split(self.q.forward(xs)?)?;
        let k = split(self.k.forward(xs)?)?;
        let v = split(self.v.forward(xs)?)?;
        let scores = q.matmul(&k.t()?)?.broadcast_add(bias)?; // [b, h, l, l], no scaling
        let attn = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?
            .to_dtype(xs.dtype())?;
        let out = attn.matmul(&v)?; // [b, h, l, c]
        let out = out.transpose(1, 2)?.reshape((b, l, h * c))?; // [b, l, h·c]
        self.o.forward(&out)
    }
}

/// `T5FeedForward`: `fc2(fc1(x) ⊙ GELU_tanh(gate(x)))`.
#[derive(Debug, Clone)]
struct FeedForward {
    gate: Linear,
    fc1: Linear,
    fc2: Linear,
}

impl FeedForward {
    fn new(cfg: &Umt5Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gate: linear(cfg.dim, cfg.dim_ffn, vb.pp("gate").pp("0"))?,
            fc1: linear(cfg.dim, cfg.dim_ffn, vb.pp("fc1"))?,
            fc2: linear(cfg.dim_ffn, cfg.dim, vb.pp("fc2"))?,
        })
    }

    /// # Shapes
    /// `xs [b, l, dim]` → `[b, l, dim]`.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let lin = self.fc1.forward(xs)?; // [b, l, dim_ffn]
        let gate = gelu_tanh(&self.gate.forward(xs)?)?; // [b, l, dim_ffn]
        self.fc2.forward(&lin.mul(&gate)?)
    }
}

/// `T5SelfAttention` (Wan's name for an encoder block): two pre-norm residual sublayers.
#[derive(Debug, Clone)]
struct Block {
    norm1: RmsNorm,
    attn: Attention,
    norm2: RmsNorm,
    ffn: FeedForward,
    /// This block's own table (umT5, `shared_pos = false`); `None` when the encoder shares one.
    pos_embedding: Option<RelativeBias>,
}

impl Block {
    fn new(cfg: &Umt5Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm1: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            norm2: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm2"))?,
            ffn: FeedForward::new(cfg, vb.pp("ffn"))?,
            pos_embedding: if cfg.shared_pos {
                None
            } else {
                Some(RelativeBias::new(cfg, vb.pp("pos_embedding"))?)
            },
        })
    }

    /// # Shapes
    /// `xs [b, l, dim]`, `keep [b, 1, 1, l]` u8 key mask (1 = token) or `None`, `shared`
    /// `[1, h, l, l]` (the encoder-wide bias when `shared_pos`) → `[b, l, dim]`.
    fn forward(
        &self,
        xs: &Tensor,
        keep: Option<&Tensor>,
        shared: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, l, _) = xs.dims3()?;
        let bias = match (&self.pos_embedding, shared) {
            (Some(own), _) => own.forward(l, l)?,
            (None, Some(shared)) => shared.clone(),
            (None, None) => candle_core::bail!("block without a position bias and no shared one"),
        }
        .to_dtype(xs.dtype())?; // [1, h, l, l]
        let bias = match keep {
            None => bias,
            Some(keep) => {
                let shape = (b, bias.dim(1)?, l, l);
                let fill = Tensor::full(dtype_min(xs.dtype()), shape, xs.device())?
                    .to_dtype(xs.dtype())?;
                keep.broadcast_as(shape)?
                    .where_cond(&bias.broadcast_as(shape)?, &fill)? // [b, h, l, l]
            }
        };
        let xs = (xs + self.attn.forward(&self.norm1.forward(xs)?, &bias)?)?;
        &xs + self.ffn.forward(&self.norm2.forward(&xs)?)?
    }
}

/// `torch.finfo(dtype).min`, the value masked keys get.
fn dtype_min(dtype: DType) -> f32 {
    match dtype {
        DType::BF16 => half::bf16::MIN.to_f32(),
        DType::F16 => half::f16::MIN.to_f32(),
        _ => f32::MIN,
    }
}

/// The umT5 encoder as FastWAM runs it (`WanTextEncoder`, encoder only, no LM head).
#[derive(Debug, Clone)]
pub struct Umt5Encoder {
    token_embedding: Embedding,
    /// The encoder-wide bias table when `shared_pos` (Wan's T5 option; umT5 has none).
    pos_embedding: Option<RelativeBias>,
    blocks: Vec<Block>,
    norm: RmsNorm,
    cfg: Umt5Config,
    dtype: DType,
}

impl Umt5Encoder {
    /// Build from a VarBuilder whose names are Wan's (`token_embedding.weight`, `blocks.{i}...`,
    /// `norm.weight`); the VarBuilder's dtype is the compute dtype (f32 or bf16).
    pub fn new(cfg: &Umt5Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let emb = vb
            .pp("token_embedding")
            .get((cfg.vocab, cfg.dim), "weight")?;
        let blocks = (0..cfg.num_layers)
            .map(|i| Block::new(cfg, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let pos_embedding = if cfg.shared_pos {
            Some(RelativeBias::new(cfg, vb.pp("pos_embedding"))?)
        } else {
            None
        };
        Ok(Self {
            token_embedding: Embedding::new(emb, cfg.dim),
            pos_embedding,
            blocks,
            norm: RmsNorm::new(cfg.dim, cfg.eps, vb.pp("norm"))?,
            cfg: cfg.clone(),
            dtype: vb.dtype(),
        })
    }

    /// The encoder's hyper-parameters.
    pub fn config(&self) -> &Umt5Config {
        &self.cfg
    }

    /// Compute dtype (the dtype the weights were loaded in).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Device the weights live on.
    pub fn device(&self) -> &Device {
        self.token_embedding.embeddings().device()
    }

    /// `WanTextEncoder(ids, mask)`: the final-norm output. Padded rows hold junk; use
    /// [`zero_padded_rows`] (or [`Umt5Encoder::encode`]) for FastWAM's context.
    ///
    /// # Shapes
    /// `ids [b, l]` (u32/i64), `mask [b, l]` (any int/float dtype, nonzero = token) or `None`
    /// → `[b, l, dim]` in the compute dtype.
    pub fn forward(&self, ids: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
        Ok(self.forward_hidden_states(ids, mask)?.0)
    }

    /// Like [`Umt5Encoder::forward`], also returning `dim + 1` hidden states: 0 is the token
    /// embedding, `k` the output of block `k − 1` (before the final norm).
    ///
    /// # Shapes
    /// `ids [b, l]`, `mask [b, l]` → (`[b, l, dim]`, `num_layers + 1` × `[b, l, dim]`).
    pub fn forward_hidden_states(
        &self,
        ids: &Tensor,
        mask: Option<&Tensor>,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        let (b, l) = ids.dims2()?;
        let keep = match mask {
            None => None,
            Some(m) => {
                if m.dims2()? != (b, l) {
                    candle_core::bail!("mask shape {:?} != ids shape {:?}", m.dims(), ids.dims())
                }
                Some(m.ne(0u32)?.reshape((b, 1, 1, l))?) // [b, 1, 1, l] u8
            }
        };
        let mut xs = self.token_embedding.forward(ids)?; // [b, l, dim]
        let shared = match &self.pos_embedding {
            Some(p) => Some(p.forward(l, l)?), // [1, h, l, l]
            None => None,
        };
        let mut hidden = Vec::with_capacity(self.blocks.len() + 1);
        hidden.push(xs.clone());
        for block in &self.blocks {
            xs = block.forward(&xs, keep.as_ref(), shared.as_ref())?;
            hidden.push(xs.clone());
        }
        Ok((self.norm.forward(&xs)?, hidden))
    }

    /// FastWAM's context: the encoder output with padded rows set to zero (`context[~mask] = 0`);
    /// the mask handed on to the DiT is then all ones.
    ///
    /// # Shapes
    /// `ids [b, l]`, `mask [b, l]` → `[b, l, dim]`.
    pub fn encode(&self, ids: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let hidden = self.forward(ids, Some(mask))?;
        zero_padded_rows(&hidden, mask)
    }

    /// Block `block`'s position bias `E_i[bucket(key − query)]` (the shared one when
    /// `shared_pos`).
    ///
    /// # Shapes
    /// → `[1, num_heads, len, len]` (table dtype as loaded).
    pub fn position_bias(&self, block: usize, len: usize) -> Result<Tensor> {
        match (self.blocks.get(block), &self.pos_embedding) {
            (Some(b), shared) => match (&b.pos_embedding, shared) {
                (Some(own), _) => own.forward(len, len),
                (None, Some(shared)) => shared.forward(len, len),
                (None, None) => candle_core::bail!("block {block} has no position bias"),
            },
            (None, _) => candle_core::bail!(
                "block {block} out of range: the encoder has {} blocks",
                self.blocks.len()
            ),
        }
    }
}

/// Set the rows of padded positions to exactly zero (FastWAM's post-processing).
///
/// # Shapes
/// `hidden [b, l, d]`, `mask [b, l]` (nonzero = token) → `[b, l, d]`.
pub fn zero_padded_rows(hidden: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, l, d) = hidden.dims3()?;
    let keep = mask.ne(0u32)?.reshape((b, l, 1))?.broadcast_as((b, l, d))?;
    let zeros = hidden.zeros_like()?;
    keep.where_cond(hidden, &zeros)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_ranges_match_the_spec_table() {
        // ARCHITECTURE §3: 0–7 → 0–7, 8–11 → 8, 12–15 → 9, 16–22 → 10, 23–31 → 11,
        // 32–45 → 12, 46–63 → 13, 64–90 → 14, ≥ 91 → 15; +16 when the key is after the query.
        let edges = [
            (8, 8),
            (11, 8),
            (12, 9),
            (15, 9),
            (16, 10),
            (22, 10),
            (23, 11),
            (31, 11),
            (32, 12),
            (45, 12),
            (46, 13),
            (63, 13),
            (64, 14),
            (90, 14),
            (91, 15),
            (1000, 15),
        ];
        for (n, b) in edges {
            assert_eq!(relative_position_bucket(-n, 32, 128), b, "r = -{n}");
            assert_eq!(relative_position_bucket(n, 32, 128), b + 16, "r = {n}");
        }
        assert_eq!(relative_position_bucket(0, 32, 128), 0);
        for n in 1..8 {
            assert_eq!(relative_position_bucket(n, 32, 128), 16 + n as usize);
        }
    }

    #[test]
    fn buckets_stay_in_range_for_other_counts() {
        for nb in [4usize, 8, 16, 32, 64] {
            for r in -500i64..500 {
                assert!(relative_position_bucket(r, nb, 128) < nb);
            }
        }
    }
}
