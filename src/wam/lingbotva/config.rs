//! LingBot-VA transformer config: the diffusers `config.json` of `WanTransformer3DModel`
//! (`modules/model.py::WanTransformer3DModel.__init__`, shared/lingbotva/ARCHITECTURE.md §0,
//! §14), its validation and the checkpoint's key → shape list derived from it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::wam::{Result, WamError};

fn default_patch() -> [usize; 3] {
    [1, 2, 2]
}
fn default_heads() -> usize {
    24
}
fn default_head_dim() -> usize {
    128
}
fn default_channels() -> usize {
    48
}
fn default_action_dim() -> usize {
    30
}
fn default_text_dim() -> usize {
    4096
}
fn default_freq_dim() -> usize {
    256
}
fn default_ffn_dim() -> usize {
    14336
}
fn default_layers() -> usize {
    30
}
fn default_true() -> bool {
    true
}
fn default_eps() -> f64 {
    1e-6
}
fn default_rope_len() -> usize {
    1024
}
fn default_attn_mode() -> String {
    "flex".into()
}

/// The transformer hyper-parameters, spelled as the reference's `config.json` spells them. A
/// missing key takes the constructor default (the Wan2.2-TI2V-5B sizes, action_dim 30).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LingBotVaConfig {
    /// Patch (t, h, w); only (1, 2, 2) is supported.
    #[serde(default = "default_patch")]
    pub patch_size: [usize; 3],
    /// Heads (24).
    #[serde(default = "default_heads")]
    pub num_attention_heads: usize,
    /// Head width hd (128; D = heads·hd).
    #[serde(default = "default_head_dim")]
    pub attention_head_dim: usize,
    /// Latent channels in (48).
    #[serde(default = "default_channels")]
    pub in_channels: usize,
    /// Latent channels out (48).
    #[serde(default = "default_channels")]
    pub out_channels: usize,
    /// Action channels A (30).
    #[serde(default = "default_action_dim")]
    pub action_dim: usize,
    /// Text-state width (4096, umT5-XXL).
    #[serde(default = "default_text_dim")]
    pub text_dim: usize,
    /// Timestep sinusoid width (256).
    #[serde(default = "default_freq_dim")]
    pub freq_dim: usize,
    /// FFN inner width (14336).
    #[serde(default = "default_ffn_dim")]
    pub ffn_dim: usize,
    /// Blocks (30).
    #[serde(default = "default_layers")]
    pub num_layers: usize,
    /// `norm2` is an affine LayerNorm before cross-attention (true; false is not supported).
    #[serde(default = "default_true")]
    pub cross_attn_norm: bool,
    /// Norm ε (1e-6).
    #[serde(default = "default_eps")]
    pub eps: f64,
    /// Length of the reference's RoPE table (positions are computed exactly here; kept for the
    /// round trip).
    #[serde(default = "default_rope_len")]
    pub rope_max_seq_len: usize,
    /// Unused by LingBot-VA (null).
    #[serde(default)]
    pub pos_embed_seq_len: Option<usize>,
    /// `flex` (training) or `torch` / `flashattn` (inference); the math is the same here.
    #[serde(default = "default_attn_mode")]
    pub attn_mode: String,
    /// Keys that do not change the math (`_class_name`, `_diffusers_version`, …).
    #[serde(flatten)]
    pub other: BTreeMap<String, serde_json::Value>,
}

impl Default for LingBotVaConfig {
    /// The constructor defaults (the real model, §0).
    fn default() -> Self {
        Self {
            patch_size: default_patch(),
            num_attention_heads: default_heads(),
            attention_head_dim: default_head_dim(),
            in_channels: default_channels(),
            out_channels: default_channels(),
            action_dim: default_action_dim(),
            text_dim: default_text_dim(),
            freq_dim: default_freq_dim(),
            ffn_dim: default_ffn_dim(),
            num_layers: default_layers(),
            cross_attn_norm: true,
            eps: default_eps(),
            rope_max_seq_len: default_rope_len(),
            pos_embed_seq_len: None,
            attn_mode: default_attn_mode(),
            other: BTreeMap::new(),
        }
    }
}

impl LingBotVaConfig {
    /// Parse a diffusers `config.json`.
    pub fn from_json_str(text: &str, source: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| WamError::Config(format!("{source}: {e}")))
    }

    /// The architecture alone, without the keys that do not change the math (`other`), so two
    /// configs of the same model compare equal.
    pub fn architecture(&self) -> Self {
        Self {
            other: BTreeMap::new(),
            ..self.clone()
        }
    }

    /// Model width D = heads · hd.
    pub fn dim(&self) -> usize {
        self.num_attention_heads * self.attention_head_dim
    }

    /// Features of one video token: `in_channels · p_t · p_h · p_w` (192).
    pub fn patch_features(&self) -> usize {
        self.in_channels * self.patch_size.iter().product::<usize>()
    }

    /// Outputs of `proj_out` per video token: `out_channels · p_t · p_h · p_w` (192).
    pub fn out_features(&self) -> usize {
        self.out_channels * self.patch_size.iter().product::<usize>()
    }

    /// The RoPE split of the head dim into pairs (temporal, height, width), §5:
    /// `f_dim = hd − 2⌊hd/3⌋`, `h_dim = w_dim = ⌊hd/3⌋`, each halved.
    pub fn rope_pairs(&self) -> (usize, usize, usize) {
        let hd = self.attention_head_dim;
        let hw = hd / 3;
        ((hd - 2 * hw) / 2, hw / 2, hw / 2)
    }

    /// Check the values this port supports; every message names the key.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(WamError::Config(m));
        if self.patch_size != [1, 2, 2] {
            return bad(format!(
                "patch_size {:?}: only [1, 2, 2] (LingBot-VA's) is supported",
                self.patch_size
            ));
        }
        for (name, v) in [
            ("num_attention_heads", self.num_attention_heads),
            ("attention_head_dim", self.attention_head_dim),
            ("in_channels", self.in_channels),
            ("out_channels", self.out_channels),
            ("action_dim", self.action_dim),
            ("text_dim", self.text_dim),
            ("ffn_dim", self.ffn_dim),
            ("num_layers", self.num_layers),
        ] {
            if v == 0 {
                return bad(format!("{name} is 0; it must be positive"));
            }
        }
        if self.freq_dim == 0 || !self.freq_dim.is_multiple_of(2) {
            return bad(format!(
                "freq_dim {}: must be a positive even number (256)",
                self.freq_dim
            ));
        }
        let hd = self.attention_head_dim;
        if !hd.is_multiple_of(2) || !(hd / 3).is_multiple_of(2) {
            return bad(format!(
                "attention_head_dim {hd}: must be even with ⌊hd/3⌋ even, so the 3-D RoPE split \
                 (hd − 2⌊hd/3⌋, ⌊hd/3⌋, ⌊hd/3⌋) has whole pairs (128: 44/42/42)"
            ));
        }
        if !self.cross_attn_norm {
            return bad("cross_attn_norm: false is not supported (LingBot-VA uses true)".into());
        }
        if self.eps.is_nan() || self.eps <= 0.0 {
            return bad(format!("eps {}: must be positive (1e-6)", self.eps));
        }
        if !["flex", "torch", "flashattn"].contains(&self.attn_mode.as_str()) {
            return bad(format!(
                "attn_mode `{}`: use `flex` (training) or `torch` / `flashattn` (inference)",
                self.attn_mode
            ));
        }
        Ok(())
    }

    /// Every checkpoint key with its shape (§14): 29 + 27·L tensors.
    pub fn param_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let d = self.dim();
        let mut m = BTreeMap::new();
        let mut lin = |p: &str, o: usize, i: usize| {
            m.insert(format!("{p}.weight"), vec![o, i]);
            m.insert(format!("{p}.bias"), vec![o]);
        };
        lin("patch_embedding_mlp", d, self.patch_features());
        lin("action_embedder", d, self.action_dim);
        for ce in ["condition_embedder", "condition_embedder_action"] {
            lin(&format!("{ce}.time_embedder.linear_1"), d, self.freq_dim);
            lin(&format!("{ce}.time_embedder.linear_2"), d, d);
            lin(&format!("{ce}.time_proj"), 6 * d, d);
            lin(&format!("{ce}.text_embedder.linear_1"), d, self.text_dim);
            lin(&format!("{ce}.text_embedder.linear_2"), d, d);
        }
        lin("proj_out", self.out_features(), d);
        lin("action_proj_out", self.action_dim, d);
        for i in 0..self.num_layers {
            let p = format!("blocks.{i}");
            for a in ["attn1", "attn2"] {
                for l in ["to_q", "to_k", "to_v", "to_out.0"] {
                    lin(&format!("{p}.{a}.{l}"), d, d);
                }
            }
            lin(&format!("{p}.ffn.net.0.proj"), self.ffn_dim, d);
            lin(&format!("{p}.ffn.net.2"), d, self.ffn_dim);
        }
        m.insert("scale_shift_table".into(), vec![1, 2, d]);
        for i in 0..self.num_layers {
            let p = format!("blocks.{i}");
            m.insert(format!("{p}.scale_shift_table"), vec![1, 6, d]);
            for a in ["attn1", "attn2"] {
                m.insert(format!("{p}.{a}.norm_q.weight"), vec![d]);
                m.insert(format!("{p}.{a}.norm_k.weight"), vec![d]);
            }
            m.insert(format!("{p}.norm2.weight"), vec![d]);
            m.insert(format!("{p}.norm2.bias"), vec![d]);
        }
        m
    }

    /// Total parameter count.
    pub fn num_params(&self) -> usize {
        self.param_shapes()
            .values()
            .map(|s| s.iter().product::<usize>())
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn real_defaults_count_839_tensors() {
        let c = LingBotVaConfig::default();
        c.validate().unwrap();
        assert_eq!(c.param_shapes().len(), 839);
        assert_eq!(c.num_params(), 5_088_872_670);
        assert_eq!(c.rope_pairs(), (22, 21, 21));
    }

    #[test]
    fn validation_names_the_key() {
        let c = LingBotVaConfig {
            attention_head_dim: 10,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("attention_head_dim 10"), "{e}");
        let c = LingBotVaConfig {
            patch_size: [1, 1, 1],
            ..Default::default()
        };
        assert!(c.validate().unwrap_err().to_string().contains("patch_size"));
        let c = LingBotVaConfig::from_json_str(r#"{"attn_mode": "sdpa"}"#, "config.json").unwrap();
        assert!(c.validate().unwrap_err().to_string().contains("attn_mode"));
    }
}
