//! Strict weight loading: every missing, unexpected or mis-shaped tensor is an error naming
//! each one and the file; bad directories and configs say how to fix them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use robust_wam::teacher::{Teacher, TeacherError};

fn tiny_a() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov3/tiny_a")
}

fn tiny_weights() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(tiny_a().join("model.safetensors"), &Device::Cpu).unwrap()
}

/// A model dir in a tempdir with tiny_a's config and the given tensors.
fn write_dir(tensors: &HashMap<String, Tensor>) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(tiny_a().join("config.json"), dir.path().join("config.json")).unwrap();
    candle_core::safetensors::save(tensors, dir.path().join("model.safetensors")).unwrap();
    dir
}

fn load_err(dir: &Path) -> String {
    match Teacher::load(dir.to_str().unwrap(), &Device::Cpu, DType::F32) {
        Ok(_) => panic!("loading {} should fail", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn missing_tensor_is_named() {
    let mut w = tiny_weights();
    w.remove("layer.1.attention.v_proj.bias").unwrap();
    let dir = write_dir(&w);
    let e = load_err(dir.path());
    assert!(
        e.contains("missing tensor: layer.1.attention.v_proj.bias"),
        "{e}"
    );
    assert!(
        e.contains(&dir.path().join("model.safetensors").display().to_string()),
        "{e}"
    );
}

#[test]
fn unexpected_tensor_is_named() {
    let mut w = tiny_weights();
    // a k bias while config.json says key_bias=false
    w.insert(
        "layer.0.attention.k_proj.bias".into(),
        Tensor::zeros(64, DType::F32, &Device::Cpu).unwrap(),
    );
    let dir = write_dir(&w);
    let e = load_err(dir.path());
    assert!(
        e.contains("unexpected tensor: layer.0.attention.k_proj.bias"),
        "{e}"
    );
}

#[test]
fn misshaped_tensor_is_named_with_both_shapes() {
    let mut w = tiny_weights();
    w.insert(
        "layer.0.mlp.up_proj.weight".into(),
        Tensor::zeros((64, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    let dir = write_dir(&w);
    let e = load_err(dir.path());
    assert!(
        e.contains("mis-shaped tensor: layer.0.mlp.up_proj.weight has shape [64, 64], config implies [128, 64]"),
        "{e}"
    );
}

#[test]
fn all_problems_are_reported_together() {
    let mut w = tiny_weights();
    w.remove("norm.weight").unwrap();
    w.remove("embeddings.cls_token").unwrap();
    w.insert(
        "extra.thing".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    w.insert(
        "embeddings.register_tokens".into(),
        Tensor::zeros((1, 2, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    let dir = write_dir(&w);
    let e = Teacher::load(dir.path().to_str().unwrap(), &Device::Cpu, DType::F32).unwrap_err();
    match &e {
        TeacherError::WeightMismatch {
            missing,
            unexpected,
            mismatched,
            ..
        } => {
            assert_eq!(missing, &["embeddings.cls_token", "norm.weight"]);
            assert_eq!(unexpected, &["extra.thing"]);
            assert_eq!(mismatched.len(), 1);
            assert_eq!(mismatched[0].name, "embeddings.register_tokens");
        }
        other => panic!("wrong error: {other}"),
    }
    let s = e.to_string();
    assert!(s.contains("2 missing, 1 unexpected, 1 mis-shaped"), "{s}");
}

#[test]
fn model_prefix_is_accepted_and_mask_token_ignored() {
    let w = tiny_weights();
    let reference = Teacher::load(tiny_a().to_str().unwrap(), &Device::Cpu, DType::F32).unwrap();
    // in-memory state_dict names (`model.layer.N.*`), and no mask_token at all
    let renamed: HashMap<String, Tensor> = w
        .into_iter()
        .filter(|(k, _)| k != "embeddings.mask_token")
        .map(|(k, v)| {
            let k = if k.starts_with("layer.") {
                format!("model.{k}")
            } else {
                k
            };
            (k, v)
        })
        .collect();
    let dir = write_dir(&renamed);
    let t = Teacher::load(dir.path().to_str().unwrap(), &Device::Cpu, DType::F32).unwrap();
    let pv = Tensor::ones((1, 3, 32, 48), DType::F32, &Device::Cpu).unwrap();
    let a = reference.cls(&pv).unwrap().to_vec2::<f32>().unwrap();
    let b = t.cls(&pv).unwrap().to_vec2::<f32>().unwrap();
    assert_eq!(a, b);
    assert_ne!(reference.weights_sha256(), t.weights_sha256());
}

#[test]
fn duplicate_prefixed_and_plain_key_is_unexpected() {
    let mut w = tiny_weights();
    let t = w["layer.0.norm1.weight"].clone();
    w.insert("model.layer.0.norm1.weight".into(), t);
    let dir = write_dir(&w);
    let e = load_err(dir.path());
    assert!(
        e.contains("unexpected tensor: model.layer.0.norm1.weight")
            || e.contains("unexpected tensor: layer.0.norm1.weight"),
        "{e}"
    );
}

#[test]
fn missing_config_json_says_what_a_dir_needs() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        tiny_a().join("model.safetensors"),
        dir.path().join("model.safetensors"),
    )
    .unwrap();
    let e = load_err(dir.path());
    assert!(e.contains("lacks config.json"), "{e}");
    assert!(e.contains("config.json + model.safetensors"), "{e}");
}

#[test]
fn missing_dir_says_how_to_fix() {
    let e = load_err(Path::new("/nonexistent/dinov3-dir"));
    assert!(e.contains("/nonexistent/dinov3-dir"), "{e}");
    assert!(e.contains("not an existing directory"), "{e}");
    assert!(e.contains("pass a local model directory"), "{e}");
}

#[test]
fn bad_config_values_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = std::fs::read_to_string(tiny_a().join("config.json")).unwrap();
    std::fs::write(
        dir.path().join("config.json"),
        cfg.replace("\"gelu\"", "\"mish\""),
    )
    .unwrap();
    std::fs::copy(
        tiny_a().join("model.safetensors"),
        dir.path().join("model.safetensors"),
    )
    .unwrap();
    let e = load_err(dir.path());
    assert!(e.contains("hidden_act \"mish\" is not supported"), "{e}");
    assert!(e.contains("config.json"), "{e}");
}

#[test]
fn unsupported_resample_in_preprocessor_config() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(tiny_a().join(f), dir.path().join(f)).unwrap();
    }
    std::fs::write(
        dir.path().join("preprocessor_config.json"),
        r#"{"resample": 3}"#,
    )
    .unwrap();
    let e = load_err(dir.path());
    assert!(e.contains("resample 3 (bicubic) is not supported"), "{e}");
    assert!(e.contains("preprocessor_config.json"), "{e}");
}

#[test]
fn unsupported_dtype_is_a_clear_error() {
    let e = Teacher::load(tiny_a().to_str().unwrap(), &Device::Cpu, DType::U8).unwrap_err();
    assert!(e.to_string().contains("f32, bf16 or f16"), "{e}");
}
