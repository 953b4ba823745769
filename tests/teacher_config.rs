//! Config parsing against HF's files: defaults, the ViT-B/16 config, and the ViT-B/16 on-disk
//! key list (tests/fixtures/dinov3/vitb16_keys.txt) versus what the loader expects.

use std::path::{Path, PathBuf};

use robust_wam::teacher::{Dinov3Config, PreprocessConfig};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov3")
}

#[test]
fn vitb16_config_parses_to_the_released_values() {
    let cfg = Dinov3Config::from_file(&fixtures().join("vitb16_config.json")).unwrap();
    assert_eq!(cfg, Dinov3Config::vitb16());
    assert_eq!(cfg.head_dim(), 64);
    assert_eq!(cfg.num_tokens(224, 224), 201);
    assert_eq!(cfg.layer_norm_eps, 1e-5);
    assert_eq!(cfg.rope_theta, 100.0);
    assert!(!cfg.key_bias && cfg.query_bias && cfg.value_bias);
}

#[test]
fn expected_tensors_match_the_vitb16_checkpoint_keys() {
    let text = std::fs::read_to_string(fixtures().join("vitb16_keys.txt")).unwrap();
    let mut on_disk: Vec<(String, Vec<usize>)> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let mut it = l.split('\t');
            let name = it.next().unwrap().to_string();
            let shape: Vec<usize> = serde_json::from_str(it.next().unwrap()).unwrap();
            (name, shape)
        })
        .filter(|(n, _)| n != "embeddings.mask_token")
        .collect();
    assert_eq!(on_disk.len(), 210);
    let mut expected = Dinov3Config::vitb16().expected_tensors();
    on_disk.sort();
    expected.sort();
    assert_eq!(expected, on_disk);
    let params: usize = expected
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(params + 768, 85_660_416); // + mask_token
}

#[test]
fn empty_config_gets_dinov3vitconfig_defaults() {
    let cfg: Dinov3Config = serde_json::from_str("{}").unwrap();
    assert_eq!(
        (
            cfg.hidden_size,
            cfg.intermediate_size,
            cfg.num_hidden_layers,
            cfg.num_attention_heads
        ),
        (384, 1536, 12, 6)
    );
    assert_eq!(
        (cfg.patch_size, cfg.num_register_tokens, cfg.image_size),
        (16, 0, 224)
    );
    assert_eq!(cfg.hidden_act, "gelu");
    assert!(!cfg.use_gated_mlp && cfg.mlp_bias && cfg.proj_bias);
    assert!(cfg.validate().is_ok());
}

#[test]
fn invalid_configs_are_explained() {
    let bad = |json: &str| {
        let c: Dinov3Config = serde_json::from_str(json).unwrap();
        c.validate().unwrap_err()
    };
    assert!(bad(r#"{"hidden_size": 100, "num_attention_heads": 3}"#).contains("not divisible"));
    assert!(bad(r#"{"hidden_size": 36, "num_attention_heads": 6}"#).contains("multiple of 4"));
    assert!(bad(r#"{"model_type": "dinov2"}"#).contains("dinov3_vit"));
    assert!(serde_json::from_str::<Dinov3Config>(r#"{"hidden_size": "big"}"#).is_err());
}

#[test]
fn preprocessor_config_fixture_is_the_default_and_serialises() {
    let p = PreprocessConfig::from_file(&fixtures().join("preprocessor_config.json")).unwrap();
    assert_eq!(p, PreprocessConfig::default());
    let v = serde_json::to_value(&p).unwrap();
    assert_eq!(v["size"]["height"], 224);
    assert_eq!(v["resample"], 2);
    let back: PreprocessConfig = serde_json::from_value(v).unwrap();
    assert_eq!(back, p);
}
