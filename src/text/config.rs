//! Encoder hyper-parameters, in Wan's own argument names (`WanTextEncoder(vocab, dim, ...)`).

use serde::{Deserialize, Serialize};

use super::TextError;

/// Hyper-parameters of a umT5 encoder (Wan's `WanTextEncoder` arguments).
///
/// The real checkpoint (`models_t5_umt5-xxl-enc-bf16`) is [`Umt5Config::xxl`]. A config can also
/// be read from Wan-style or transformers-style JSON ([`Umt5Config::from_json_str`]) or inferred
/// from the tensor shapes of a checkpoint (see [`super::Umt5Weights::infer_config`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Umt5Config {
    /// Rows of the token embedding table (256384 for umT5-XXL).
    pub vocab: usize,
    /// Model width `d_model`.
    pub dim: usize,
    /// Attention width `num_heads · d_kv` (may differ from `dim`).
    pub dim_attn: usize,
    /// Hidden width of the gated FFN `d_ff`.
    pub dim_ffn: usize,
    /// Number of attention heads.
    pub num_heads: usize,
    /// Number of encoder blocks.
    pub num_layers: usize,
    /// Relative-position buckets per block table.
    pub num_buckets: usize,
    /// Wan's `shared_pos`: `false` for umT5 (one bias table per block); `true` is Wan's T5
    /// option with one encoder-wide table (`pos_embedding.embedding.weight`).
    #[serde(default)]
    pub shared_pos: bool,
    /// Largest distance the log buckets resolve (always 128 in Wan).
    #[serde(default = "default_max_dist")]
    pub max_dist: usize,
    /// RMSNorm epsilon.
    #[serde(default = "default_eps")]
    pub eps: f64,
}

fn default_max_dist() -> usize {
    128
}

fn default_eps() -> f64 {
    1e-6
}

/// transformers' `UMT5Config` fields we read (the rest of the file is ignored).
#[derive(Debug, Deserialize)]
struct HfUmt5Config {
    vocab_size: usize,
    d_model: usize,
    d_kv: usize,
    d_ff: usize,
    num_layers: usize,
    num_heads: usize,
    #[serde(default = "default_buckets")]
    relative_attention_num_buckets: usize,
    #[serde(default = "default_max_dist")]
    relative_attention_max_distance: usize,
    #[serde(default = "default_eps")]
    layer_norm_epsilon: f64,
    #[serde(default)]
    feed_forward_proj: Option<String>,
}

fn default_buckets() -> usize {
    32
}

impl Umt5Config {
    /// umT5-XXL as FastWAM loads it: 24 layers, d_model 4096, 64 heads × 64, d_ff 10240.
    pub fn xxl() -> Self {
        Self {
            vocab: 256_384,
            dim: 4096,
            dim_attn: 4096,
            dim_ffn: 10_240,
            num_heads: 64,
            num_layers: 24,
            num_buckets: 32,
            shared_pos: false,
            max_dist: 128,
            eps: 1e-6,
        }
    }

    /// A tiny debug config (the parity fixture's shape: d 64, 4 heads, 2 layers, vocab 512).
    pub fn tiny() -> Self {
        Self {
            vocab: 512,
            dim: 64,
            dim_attn: 64,
            dim_ffn: 128,
            num_heads: 4,
            num_layers: 2,
            num_buckets: 32,
            shared_pos: false,
            max_dist: 128,
            eps: 1e-6,
        }
    }

    /// Per-head width `dim_attn / num_heads`.
    pub fn head_dim(&self) -> usize {
        self.dim_attn / self.num_heads
    }

    /// Parameter count (embedding included).
    pub fn num_params(&self) -> usize {
        let bias = self.num_buckets * self.num_heads;
        let per_block = 2 * self.dim
            + 3 * self.dim * self.dim_attn
            + self.dim_attn * self.dim
            + 3 * self.dim * self.dim_ffn
            + if self.shared_pos { 0 } else { bias };
        let shared = if self.shared_pos { bias } else { 0 };
        self.vocab * self.dim + shared + self.num_layers * per_block + self.dim
    }

    /// Parse a config from JSON in any of three forms: Wan's argument names (this struct),
    /// transformers' `UMT5Config` (`d_model`, `d_kv`, ...), or an object holding either under
    /// `wan_text_encoder` / `hf_umt5` (the parity fixture's `config.json`).
    pub fn from_json_str(text: &str, origin: &str) -> Result<Self, TextError> {
        let bad = |msg: String| TextError::Config {
            origin: origin.to_string(),
            msg,
        };
        let value: serde_json::Value =
            serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
        let value = match value.get("wan_text_encoder") {
            Some(inner) => inner.clone(),
            None => value,
        };
        let cfg = if value.get("d_model").is_some() || value.get("hf_umt5").is_some() {
            let hf = value.get("hf_umt5").cloned().unwrap_or(value);
            let hf: HfUmt5Config = serde_json::from_value(hf)
                .map_err(|e| bad(format!("not a transformers UMT5Config: {e}")))?;
            if let Some(proj) = hf.feed_forward_proj.as_deref() {
                if proj != "gated-gelu" {
                    return Err(bad(format!(
                        "feed_forward_proj is {proj:?}; FastWAM's umT5 is \"gated-gelu\""
                    )));
                }
            }
            Self {
                vocab: hf.vocab_size,
                dim: hf.d_model,
                dim_attn: hf.num_heads * hf.d_kv,
                dim_ffn: hf.d_ff,
                num_heads: hf.num_heads,
                num_layers: hf.num_layers,
                num_buckets: hf.relative_attention_num_buckets,
                shared_pos: false,
                max_dist: hf.relative_attention_max_distance,
                eps: hf.layer_norm_epsilon,
            }
        } else {
            serde_json::from_value(value)
                .map_err(|e| bad(format!("not a WanTextEncoder config: {e}")))?
        };
        cfg.validate().map_err(bad)?;
        Ok(cfg)
    }

    /// Cross-field checks; the message says which value is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("vocab", self.vocab),
            ("dim", self.dim),
            ("dim_attn", self.dim_attn),
            ("dim_ffn", self.dim_ffn),
            ("num_heads", self.num_heads),
            ("num_layers", self.num_layers),
            ("num_buckets", self.num_buckets),
            ("max_dist", self.max_dist),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(format!("{name} must be > 0"));
            }
        }
        if !self.dim_attn.is_multiple_of(self.num_heads) {
            return Err(format!(
                "dim_attn {} is not divisible by num_heads {}",
                self.dim_attn, self.num_heads
            ));
        }
        if self.num_buckets < 4 {
            return Err(format!(
                "num_buckets {} is too small for bidirectional buckets (need >= 4)",
                self.num_buckets
            ));
        }
        if self.eps.is_nan() || self.eps <= 0.0 {
            return Err(format!("eps {} must be > 0", self.eps));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xxl_has_5_68b_params() {
        let n = Umt5Config::xxl().num_params();
        assert_eq!(n, 5_680_910_336);
    }

    #[test]
    fn hf_and_wan_json_agree() {
        let hf = r#"{"model_type":"umt5","vocab_size":512,"d_model":64,"d_kv":16,"d_ff":128,
            "num_layers":2,"num_heads":4,"relative_attention_num_buckets":32,
            "relative_attention_max_distance":128,"layer_norm_epsilon":1e-6,
            "feed_forward_proj":"gated-gelu"}"#;
        let wan = r#"{"vocab":512,"dim":64,"dim_attn":64,"dim_ffn":128,"num_heads":4,
            "num_layers":2,"num_buckets":32,"shared_pos":false,"max_dist":128,"eps":1e-6}"#;
        let a = Umt5Config::from_json_str(hf, "hf").unwrap();
        let b = Umt5Config::from_json_str(wan, "wan").unwrap();
        assert_eq!(a, b);
        assert_eq!(a, Umt5Config::tiny());
    }

    #[test]
    fn typo_and_bad_values_are_errors() {
        let typo = r#"{"vocab":512,"dim":64,"dim_atn":64,"dim_ffn":128,"num_heads":4,
            "num_layers":2,"num_buckets":32}"#;
        let err = Umt5Config::from_json_str(typo, "x.json")
            .unwrap_err()
            .to_string();
        assert!(err.contains("dim_atn"), "{err}");
        let mut c = Umt5Config::tiny();
        c.dim_attn = 63;
        assert!(c.validate().unwrap_err().contains("divisible"));
        c = Umt5Config::tiny();
        c.num_buckets = 2;
        assert!(c.validate().is_err());
    }
}
