//! Encoder hyper-parameters, in Wan's own argument names (`WanTextEncoder(vocab, dim, ...)`).
//!
//! One struct serves both encoders of the crate: umT5 (FastWAM, one relative-position bias table
//! per block) and T5 v1.1 (GE-Act / LTX-Video's `google/t5-v1_1-xxl` encoder, one table in block
//! 0 shared by every block). [`Umt5Config::shared_pos`] is the only architectural difference;
//! [`EncoderFamily`] names it.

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

/// The two encoder families a [`Umt5Config`] describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderFamily {
    /// umT5 (`model_type: "umt5"`): a bias table per block (FastWAM's text encoder).
    Umt5,
    /// T5 v1.1 (`model_type: "t5"`): one bias table, block 0's, shared by all blocks (GE-Act /
    /// LTX-Video's text encoder).
    T5,
}

impl EncoderFamily {
    /// transformers' `model_type` of the family (`"umt5"` / `"t5"`).
    pub fn model_type(self) -> &'static str {
        match self {
            EncoderFamily::Umt5 => "umt5",
            EncoderFamily::T5 => "t5",
        }
    }

    /// The family of a transformers `model_type`; `None` for any other model.
    pub fn from_model_type(model_type: &str) -> Option<Self> {
        match model_type {
            "umt5" => Some(EncoderFamily::Umt5),
            "t5" => Some(EncoderFamily::T5),
            _ => None,
        }
    }
}

/// The same struct under the name GE-Act's side of the crate uses (T5 v1.1 configs are
/// [`Umt5Config`]s with `shared_pos = true`, e.g. [`Umt5Config::xxl_v1_1`]).
pub type T5Config = Umt5Config;

/// transformers' `UMT5Config` / `T5Config` fields we read (the rest of the file is ignored).
#[derive(Debug, Deserialize)]
struct HfUmt5Config {
    #[serde(default)]
    model_type: Option<String>,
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

    /// T5 v1.1-XXL's encoder (`google/t5-v1_1-xxl`, LTX-Video's `text_encoder/`, GE-Act's text
    /// encoder): 24 layers, d_model 4096, 64 heads × 64, d_ff 10240, vocab 32128, one shared
    /// bias table of 32 buckets (max distance 128), eps 1e-6.
    pub fn xxl_v1_1() -> Self {
        Self {
            vocab: 32_128,
            dim: 4096,
            dim_attn: 4096,
            dim_ffn: 10_240,
            num_heads: 64,
            num_layers: 24,
            num_buckets: 32,
            shared_pos: true,
            max_dist: 128,
            eps: 1e-6,
        }
    }

    /// umT5 or T5 v1.1 (from [`Umt5Config::shared_pos`]).
    pub fn family(&self) -> EncoderFamily {
        if self.shared_pos {
            EncoderFamily::T5
        } else {
            EncoderFamily::Umt5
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
    /// transformers' `UMT5Config` or `T5Config` (`d_model`, `d_kv`, ...; `model_type: "t5"` gives
    /// the shared bias table of T5 v1.1, `"umt5"` or no `model_type` one table per block), or an
    /// object holding either under `wan_text_encoder` / `hf_umt5` (the umT5 parity fixture's
    /// `config.json`).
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
                .map_err(|e| bad(format!("not a transformers UMT5Config/T5Config: {e}")))?;
            let family = match hf.model_type.as_deref() {
                None => EncoderFamily::Umt5,
                Some(m) => EncoderFamily::from_model_type(m).ok_or_else(|| {
                    bad(format!(
                        "model_type is {m:?}; this encoder reads \"umt5\" (FastWAM) or \"t5\" \
                         (T5 v1.1, GE-Act / LTX-Video's text_encoder)"
                    ))
                })?,
            };
            if let Some(proj) = hf.feed_forward_proj.as_deref() {
                if proj != "gated-gelu" {
                    return Err(bad(format!(
                        "feed_forward_proj is {proj:?}; umT5 and T5 v1.1 are \"gated-gelu\" \
                         (the original T5's \"relu\" FFN is not supported)"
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
                shared_pos: family == EncoderFamily::T5,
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
    fn t5_v1_1_xxl_has_4_76b_params_and_reads_from_its_config_json() {
        // transformers' T5EncoderModel(google/t5-v1_1-xxl) has 4,762,310,656 parameters.
        assert_eq!(Umt5Config::xxl_v1_1().num_params(), 4_762_310_656);
        // LTX-Video's text_encoder/config.json (fields that matter).
        let hf = r#"{"architectures":["T5EncoderModel"],"model_type":"t5","d_ff":10240,
            "d_kv":64,"d_model":4096,"dense_act_fn":"gelu_new","feed_forward_proj":"gated-gelu",
            "is_gated_act":true,"layer_norm_epsilon":1e-06,"num_decoder_layers":24,
            "num_heads":64,"num_layers":24,"relative_attention_max_distance":128,
            "relative_attention_num_buckets":32,"tie_word_embeddings":false,
            "torch_dtype":"bfloat16","vocab_size":32128}"#;
        let c = Umt5Config::from_json_str(hf, "config.json").unwrap();
        assert_eq!(c, T5Config::xxl_v1_1());
        assert_eq!(c.family(), EncoderFamily::T5);
        let relu = hf.replace("gated-gelu", "relu");
        let e = Umt5Config::from_json_str(&relu, "c.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"relu\""), "{e}");
        let bert = hf.replace("\"t5\"", "\"bert\"");
        let e = Umt5Config::from_json_str(&bert, "c.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"bert\""), "{e}");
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
