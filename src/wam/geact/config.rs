//! GE-Act model config: the DiT's diffusers `config.json` keys
//! (`LTXVideoTransformer3DModel`, shared/geact/ARCHITECTURE.md §4.1) plus the action-expert
//! settings the real `config.json` omits (§13: they reach the reference's `__init__` through
//! `**kwargs`, so a port takes them from the model YAML), its validation, and the checkpoint's
//! key → shape list derived from it.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::wam::{Result, WamError};

fn default_eps() -> f64 {
    1e-6
}
fn default_max_view() -> usize {
    3
}
fn default_one() -> usize {
    1
}
fn default_true() -> bool {
    true
}
fn default_qk_norm() -> String {
    "rms_norm_across_heads".into()
}
fn default_act() -> String {
    "gelu-approximate".into()
}

/// The DiT + action expert hyper-parameters, spelled as the reference's `config.json` /
/// `diffusion_model.config` YAML spells them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeActDitConfig {
    /// Latent channels C in.
    pub in_channels: usize,
    /// Latent channels out (= C).
    pub out_channels: usize,
    /// Video heads H.
    pub num_attention_heads: usize,
    /// Video head width dh (D = H·dh).
    pub attention_head_dim: usize,
    /// Layers L (video and action alike).
    pub num_layers: usize,
    /// Text-state width Ct (4096 for T5-v1.1-XXL).
    pub caption_channels: usize,
    /// Must equal D (the text goes through `caption_projection` first).
    pub cross_attention_dim: usize,
    /// Block norm ε (1e-6).
    #[serde(default = "default_eps")]
    pub norm_eps: f64,
    /// Rows of `view_embed` (3).
    #[serde(default = "default_max_view")]
    pub max_view: usize,
    /// Spatial patch (1: GE-Act packs latents 1×1×1).
    #[serde(default = "default_one")]
    pub patch_size: usize,
    /// Temporal patch (1).
    #[serde(default = "default_one")]
    pub patch_size_t: usize,
    /// `rms_norm_across_heads`.
    #[serde(default = "default_qk_norm")]
    pub qk_norm: String,
    /// `gelu-approximate`.
    #[serde(default = "default_act")]
    pub activation_fn: String,
    /// Linear biases in attention (true).
    #[serde(default = "default_true")]
    pub attention_bias: bool,
    /// Bias of `to_out.0` (true).
    #[serde(default = "default_true")]
    pub attention_out_bias: bool,
    /// Affine block norms (false in GE-Act).
    #[serde(default)]
    pub norm_elementwise_affine: bool,
    /// The view embedding (true).
    #[serde(default = "default_true")]
    pub use_view_embed: bool,
    /// The action expert is present (true).
    #[serde(default = "default_true")]
    pub action_expert: bool,
    /// Action/state channels in `a_in` (15 on LIBERO: 7 actions + 8 states).
    pub action_in_channels: Option<usize>,
    /// Action channels out (defaults to `action_in_channels`).
    pub action_out_channels: Option<usize>,
    /// Action heads Ha.
    pub action_num_attention_heads: Option<usize>,
    /// Action head width dha (Da = Ha·dha).
    pub action_attention_head_dim: Option<usize>,
    /// Keys the reference writes that do not change the math (`_class_name`,
    /// `_diffusers_version`, …).
    #[serde(flatten)]
    pub other: BTreeMap<String, serde_json::Value>,
}

impl GeActDitConfig {
    /// The LIBERO GE-Act config (`configs/ltx_model/libero/action_model_libero.yaml`, §0).
    pub fn libero() -> Self {
        Self {
            in_channels: 128,
            out_channels: 128,
            num_attention_heads: 32,
            attention_head_dim: 64,
            num_layers: 28,
            caption_channels: 4096,
            cross_attention_dim: 2048,
            norm_eps: 1e-6,
            max_view: 3,
            patch_size: 1,
            patch_size_t: 1,
            qk_norm: default_qk_norm(),
            activation_fn: default_act(),
            attention_bias: true,
            attention_out_bias: true,
            norm_elementwise_affine: false,
            use_view_embed: true,
            action_expert: true,
            action_in_channels: Some(15),
            action_out_channels: Some(15),
            action_num_attention_heads: Some(16),
            action_attention_head_dim: Some(32),
            other: BTreeMap::new(),
        }
    }

    /// The AgiBot GE-Act config (`configs/ltx_model/policy_model.yaml`): a = 14.
    pub fn agibot() -> Self {
        Self {
            action_in_channels: Some(14),
            action_out_channels: Some(14),
            ..Self::libero()
        }
    }

    /// Parse a diffusers `config.json` (or the YAML's `diffusion_model.config` as JSON).
    pub fn from_json_str(text: &str, source: &str) -> Result<Self> {
        serde_json::from_str(text).map_err(|e| WamError::Config(format!("{source}: {e}")))
    }

    /// Video width D.
    pub fn dim(&self) -> usize {
        self.num_attention_heads * self.attention_head_dim
    }

    /// Action width Da.
    pub fn action_dim_model(&self) -> usize {
        self.action_num_attention_heads.unwrap_or(0) * self.action_attention_head_dim.unwrap_or(0)
    }

    /// Action channels in.
    pub fn a_in(&self) -> usize {
        self.action_in_channels.unwrap_or(0)
    }

    /// Action channels out.
    pub fn a_out(&self) -> usize {
        self.action_out_channels.unwrap_or(self.a_in())
    }

    /// The architecture alone: without the keys that do not change the math (`other`), and
    /// with `action_out_channels` resolved (unset = `action_in_channels`), so two configs of the
    /// same model compare equal.
    pub fn architecture(&self) -> Self {
        Self {
            other: BTreeMap::new(),
            action_out_channels: self.action_out_channels.or(self.action_in_channels),
            ..self.clone()
        }
    }

    /// Fill the action-expert settings a real `config.json` lacks from `from` (the model
    /// YAML); a value both give must agree.
    pub fn with_action_settings(mut self, from: &GeActDitConfig) -> Result<Self> {
        fn merge(
            name: &str,
            ours: &mut Option<usize>,
            theirs: Option<usize>,
        ) -> std::result::Result<(), String> {
            match (*ours, theirs) {
                (Some(a), Some(b)) if a != b => Err(format!(
                    "{name}: config.json says {a}, the model config says {b}"
                )),
                (None, b) => {
                    *ours = b;
                    Ok(())
                }
                _ => Ok(()),
            }
        }
        merge(
            "action_in_channels",
            &mut self.action_in_channels,
            from.action_in_channels,
        )
        .and_then(|_| {
            merge(
                "action_out_channels",
                &mut self.action_out_channels,
                from.action_out_channels,
            )
        })
        .and_then(|_| {
            merge(
                "action_num_attention_heads",
                &mut self.action_num_attention_heads,
                from.action_num_attention_heads,
            )
        })
        .and_then(|_| {
            merge(
                "action_attention_head_dim",
                &mut self.action_attention_head_dim,
                from.action_attention_head_dim,
            )
        })
        .map_err(WamError::Config)?;
        Ok(self)
    }

    /// Check what the port supports and that the widths agree; errors name the key.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(WamError::Config(m));
        if self.action_in_channels.is_none()
            || self.action_num_attention_heads.is_none()
            || self.action_attention_head_dim.is_none()
        {
            return bad(
                "the action-expert settings (action_in_channels, action_num_attention_heads, \
                 action_attention_head_dim) are missing: real GE-Act config.json files omit \
                 them (ARCHITECTURE §13); put them under `dit:` in the model config"
                    .into(),
            );
        }
        if !self.action_expert {
            return bad(
                "action_expert: false is not supported (GE-Act needs the action expert)".into(),
            );
        }
        if self.patch_size != 1 || self.patch_size_t != 1 {
            return bad(format!(
                "patch_size {} / patch_size_t {}: only 1 × 1 × 1 (GE-Act's) is supported",
                self.patch_size, self.patch_size_t
            ));
        }
        if self.qk_norm != "rms_norm_across_heads" {
            return bad(format!(
                "qk_norm `{}`: only `rms_norm_across_heads` is supported",
                self.qk_norm
            ));
        }
        if self.activation_fn != "gelu-approximate" {
            return bad(format!(
                "activation_fn `{}`: only `gelu-approximate` is supported",
                self.activation_fn
            ));
        }
        if !self.attention_bias || !self.attention_out_bias || self.norm_elementwise_affine {
            return bad(
                "attention_bias/attention_out_bias must be true and norm_elementwise_affine \
                 false (GE-Act's)"
                    .into(),
            );
        }
        if !self.use_view_embed {
            return bad("use_view_embed: false is not supported".into());
        }
        if self.cross_attention_dim != self.dim() {
            return bad(format!(
                "cross_attention_dim {} must equal num_attention_heads × attention_head_dim = {}",
                self.cross_attention_dim,
                self.dim()
            ));
        }
        if !self.dim().is_multiple_of(2) || !self.action_dim_model().is_multiple_of(2) {
            return bad(format!(
                "the widths D {} and Da {} must be even (RoPE pairs)",
                self.dim(),
                self.action_dim_model()
            ));
        }
        if self.num_layers == 0 || self.in_channels == 0 || self.a_in() == 0 {
            return bad("num_layers, in_channels and action_in_channels must be > 0".into());
        }
        Ok(())
    }

    /// Every checkpoint key with its shape (§13's table).
    pub fn param_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let d = self.dim();
        let da = self.action_dim_model();
        let c = self.in_channels;
        let mut m = BTreeMap::new();
        let mut put = |k: String, s: Vec<usize>| {
            m.insert(k, s);
        };
        let lin = |put: &mut dyn FnMut(String, Vec<usize>), p: &str, o: usize, i: usize| {
            put(format!("{p}.weight"), vec![o, i]);
            put(format!("{p}.bias"), vec![o]);
        };
        lin(&mut put, "proj_in", d, c);
        put("scale_shift_table".into(), vec![2, d]);
        lin(
            &mut put,
            "time_embed.emb.timestep_embedder.linear_1",
            d,
            256,
        );
        lin(&mut put, "time_embed.emb.timestep_embedder.linear_2", d, d);
        lin(&mut put, "time_embed.linear", 6 * d, d);
        put("view_embed".into(), vec![self.max_view, d]);
        lin(&mut put, "view_ada.1", 6 * d, d);
        lin(
            &mut put,
            "caption_projection.linear_1",
            d,
            self.caption_channels,
        );
        lin(&mut put, "caption_projection.linear_2", d, d);
        for i in 0..self.num_layers {
            let p = format!("transformer_blocks.{i}");
            put(format!("{p}.scale_shift_table"), vec![6, d]);
            for a in ["attn1", "attn2"] {
                for l in ["to_q", "to_k", "to_v", "to_out.0"] {
                    lin(&mut put, &format!("{p}.{a}.{l}"), d, d);
                }
                put(format!("{p}.{a}.norm_q.weight"), vec![d]);
                put(format!("{p}.{a}.norm_k.weight"), vec![d]);
            }
            lin(&mut put, &format!("{p}.ff.net.0.proj"), 4 * d, d);
            lin(&mut put, &format!("{p}.ff.net.2"), d, 4 * d);
        }
        lin(&mut put, "proj_out", self.out_channels, d);
        lin(&mut put, "action_proj_in", da, self.a_in());
        put("action_scale_shift_table".into(), vec![2, da]);
        lin(
            &mut put,
            "action_time_embed.emb.timestep_embedder.linear_1",
            da,
            256,
        );
        lin(
            &mut put,
            "action_time_embed.emb.timestep_embedder.linear_2",
            da,
            da,
        );
        lin(&mut put, "action_time_embed.linear", 6 * da, da);
        for i in 0..self.num_layers {
            let p = format!("action_blocks.{i}");
            put(format!("{p}.scale_shift_table"), vec![6, da]);
            for l in ["to_q", "to_k", "to_v", "to_out.0"] {
                lin(&mut put, &format!("{p}.attn1.{l}"), da, da);
            }
            lin(&mut put, &format!("{p}.attn2.to_q"), da, da);
            lin(&mut put, &format!("{p}.attn2.to_out.0"), da, da);
            lin(&mut put, &format!("{p}.attn2.to_k"), da, d);
            lin(&mut put, &format!("{p}.attn2.to_v"), da, d);
            for a in ["attn1", "attn2"] {
                put(format!("{p}.{a}.norm_q.weight"), vec![da]);
                put(format!("{p}.{a}.norm_k.weight"), vec![da]);
            }
            lin(&mut put, &format!("{p}.ff.net.0.proj"), 4 * da, da);
            lin(&mut put, &format!("{p}.ff.net.2"), da, 4 * da);
        }
        lin(&mut put, "action_proj_out", self.a_out(), da);
        m
    }

    /// The number of parameters (from [`Self::param_shapes`]).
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
    fn libero_counts_match_the_spec() {
        let c = GeActDitConfig::libero();
        c.validate().unwrap();
        let shapes = c.param_shapes();
        assert_eq!(shapes.len(), 1429);
        assert_eq!(c.num_params(), 2_112_367_247);
        let ag = GeActDitConfig::agibot();
        assert_eq!(ag.num_params(), 2_112_366_222);
    }

    #[test]
    fn missing_action_settings_are_named() {
        let text = r#"{"in_channels":16,"out_channels":16,"num_attention_heads":2,
            "attention_head_dim":16,"num_layers":4,"caption_channels":24,
            "cross_attention_dim":32,"_class_name":"LTXVideoTransformer3DModel"}"#;
        let c = GeActDitConfig::from_json_str(text, "config.json").unwrap();
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("action_num_attention_heads"), "{e}");
        let mut y = c.clone();
        y.action_in_channels = Some(15);
        y.action_num_attention_heads = Some(2);
        y.action_attention_head_dim = Some(8);
        let merged = c.with_action_settings(&y).unwrap();
        merged.validate().unwrap();
        assert_eq!(merged.action_dim_model(), 16);
        assert_eq!(merged.a_out(), 15);
        let mut z = y.clone();
        z.action_in_channels = Some(14);
        let e = y.with_action_settings(&z).unwrap_err().to_string();
        assert!(e.contains("15") && e.contains("14"), "{e}");
    }
}
