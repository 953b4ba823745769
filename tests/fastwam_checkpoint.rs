//! FastWAM checkpoints: the reference `.pt` payload (f32 and bf16), safetensors, strict key
//! checks, save → load round trip, and the real LIBERO config's key/shape list (no allocation).

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::max_abs;
use robust_wam::wam::fastwam::checkpoint::{read_checkpoint, save_safetensors};
use robust_wam::wam::fastwam::config::FastWamConfig;
use robust_wam::wam::fastwam::FastWam;

fn fx(name: &str) -> PathBuf {
    common::fixture("fastwam", name)
}

fn tiny() -> FastWamConfig {
    FastWamConfig::from_yaml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/fastwam_tiny.yaml"),
    )
    .unwrap()
}

#[test]
fn pt_payload_f32_equals_fixture_weights() {
    let reference = read_checkpoint(&fx("fastwam_weights.safetensors"))
        .unwrap()
        .tensors;
    let ck = read_checkpoint(&fx("checkpoint_tiny.pt")).unwrap();
    assert_eq!(ck.step, Some(1234));
    assert_eq!(ck.torch_dtype.as_deref(), Some("torch.float32"));
    assert_eq!(ck.tensors.len(), 139);
    for (k, t) in &reference {
        let got = ck
            .tensors
            .get(k)
            .unwrap_or_else(|| panic!("{k} missing from .pt"));
        assert_eq!(got.dims(), t.dims(), "{k}");
        assert_eq!(max_abs(got, t), 0.0, "{k}");
    }
    FastWam::load(&tiny(), &fx("checkpoint_tiny.pt"), &Device::Cpu, DType::F32).unwrap();
}

#[test]
fn pt_payload_bf16_equals_rounded_weights() {
    let reference = read_checkpoint(&fx("fastwam_weights.safetensors"))
        .unwrap()
        .tensors;
    let ck = read_checkpoint(&fx("checkpoint_tiny_bf16.pt")).unwrap();
    assert_eq!(ck.torch_dtype.as_deref(), Some("torch.bfloat16"));
    for (k, t) in &reference {
        let got = &ck.tensors[k];
        assert_eq!(got.dtype(), DType::BF16, "{k}");
        assert_eq!(max_abs(got, &t.to_dtype(DType::BF16).unwrap()), 0.0, "{k}");
    }
    // loads into an f32 model (weights upcast from bf16)
    FastWam::load(
        &tiny(),
        &fx("checkpoint_tiny_bf16.pt"),
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
}

#[test]
fn strict_loading_names_every_problem() {
    let mut t: HashMap<String, Tensor> = read_checkpoint(&fx("fastwam_weights.safetensors"))
        .unwrap()
        .tensors;
    t.remove("mot.mixtures.video.blocks.1.ffn.0.bias");
    t.insert(
        "mot.mixtures.video.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
    );
    t.insert(
        "mot.mixtures.action.head.bias".into(),
        Tensor::zeros(9, DType::F32, &Device::Cpu).unwrap(),
    );
    let err =
        match FastWam::from_tensors(&tiny(), t, "broken.safetensors", &Device::Cpu, DType::F32) {
            Ok(_) => panic!("strict load accepted a broken checkpoint"),
            Err(e) => e.to_string(),
        };
    assert!(err.contains("broken.safetensors"), "{err}");
    assert!(
        err.contains("missing: mot.mixtures.video.blocks.1.ffn.0.bias"),
        "{err}"
    );
    assert!(
        err.contains("unexpected: mot.mixtures.video.extra.weight"),
        "{err}"
    );
    assert!(
        err.contains("mis-shaped: mot.mixtures.action.head.bias is [9]"),
        "{err}"
    );
}

#[test]
fn save_round_trips_with_reference_keys() {
    let model =
        FastWam::load(&tiny(), &fx("checkpoint_tiny.pt"), &Device::Cpu, DType::F32).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fastwam.safetensors");
    save_safetensors(&model.state_dict(), &p).unwrap();
    // the trait writes the same tensors (and the .pt payload) by extension
    use robust_wam::wam::WorldActionModel;
    let p2 = dir.path().join("via_trait.safetensors");
    model.save_checkpoint(&p2, 7).unwrap();
    let p3 = dir.path().join("via_trait.pt");
    model.save_checkpoint(&p3, 7).unwrap();
    assert_eq!(read_checkpoint(&p3).unwrap().step, Some(7));
    assert!(model
        .save_checkpoint(&dir.path().join("x.bin2"), 7)
        .is_err());
    let reference = read_checkpoint(&fx("fastwam_weights.safetensors"))
        .unwrap()
        .tensors;
    let back = read_checkpoint(&p).unwrap().tensors;
    let mut a: Vec<&String> = reference.keys().collect();
    let mut b: Vec<&String> = back.keys().collect();
    a.sort();
    b.sort();
    assert_eq!(a, b, "saved keys are the reference's keys");
    for (k, t) in &reference {
        assert_eq!(back[k].dims(), t.dims());
        assert_eq!(max_abs(&back[k], t), 0.0, "{k}");
    }
    FastWam::load(&tiny(), &p, &Device::Cpu, DType::F32).unwrap();
}

#[test]
fn libero_config_has_exactly_the_real_keys_and_shapes() {
    let cfg = FastWamConfig::from_yaml_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/fastwam_libero.yaml"),
    )
    .unwrap();
    let js: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(fx("real_config_param_shapes.json")).unwrap(),
    )
    .unwrap();
    let mut want = std::collections::BTreeMap::new();
    for (k, v) in js["mot"].as_object().unwrap() {
        want.insert(
            format!("mot.{k}"),
            serde_json::from_value::<Vec<usize>>(v.clone()).unwrap(),
        );
    }
    for (k, v) in js["proprio_encoder"].as_object().unwrap() {
        want.insert(
            format!("proprio_encoder.{k}"),
            serde_json::from_value::<Vec<usize>>(v.clone()).unwrap(),
        );
    }
    let ours = cfg.param_shapes();
    assert_eq!(ours.len(), 1651);
    assert_eq!(ours, want);
    let count = |p: &str| -> u64 {
        ours.iter()
            .filter(|(k, _)| k.starts_with(p))
            .map(|(_, s)| s.iter().product::<usize>() as u64)
            .sum()
    };
    assert_eq!(count("mot.mixtures.video."), 4_999_787_712);
    assert_eq!(count("mot.mixtures.action."), 1_020_886_023);
    assert_eq!(count("proprio_encoder."), 36_864);
}

#[test]
fn yaml_typos_are_errors() {
    let s = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/fastwam_tiny.yaml"),
    )
    .unwrap();
    let err = FastWamConfig::from_yaml_str(&s.replace("ffn_dim: 128", "ffn_dims: 128"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("ffn_dims"), "{err}");
    let err = FastWamConfig::from_yaml_str(&s.replace("attn_head_dim: 24", "attn_head_dim: 16"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("attn_head_dim"), "{err}");
}

#[test]
fn pt_payload_round_trips_f32_and_bf16() {
    use robust_wam::wam::fastwam::checkpoint::save_payload;
    let model =
        FastWam::load(&tiny(), &fx("checkpoint_tiny.pt"), &Device::Cpu, DType::F32).unwrap();
    let sd = model.state_dict();
    let dir = tempfile::tempdir().unwrap();
    for (dtype, name) in [
        (DType::F32, "torch.float32"),
        (DType::BF16, "torch.bfloat16"),
    ] {
        let p = dir.path().join(format!("step_{name}.pt"));
        save_payload(&sd, 1234, dtype, &p).unwrap();
        let back = read_checkpoint(&p).unwrap();
        assert_eq!(back.step, Some(1234));
        assert_eq!(back.torch_dtype.as_deref(), Some(name));
        assert_eq!(back.tensors.len(), sd.len());
        let reference = if dtype == DType::F32 {
            read_checkpoint(&fx("checkpoint_tiny.pt")).unwrap().tensors
        } else {
            read_checkpoint(&fx("checkpoint_tiny_bf16.pt"))
                .unwrap()
                .tensors
        };
        for (k, t) in &reference {
            assert_eq!(back.tensors[k].dtype(), t.dtype(), "{k}");
            assert_eq!(back.tensors[k].dims(), t.dims(), "{k}");
            assert_eq!(max_abs(&back.tensors[k], t), 0.0, "{k}");
        }
    }
}

#[test]
fn wan22_base_dit_shards_load_under_the_video_prefix() {
    use robust_wam::wam::fastwam::checkpoint::read_wan22_video_dit;
    let all = read_checkpoint(&fx("fastwam_weights.safetensors"))
        .unwrap()
        .tensors;
    let video: Vec<(String, Tensor)> = all
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix("mot.mixtures.video.")
                .map(|s| (s.to_string(), v.clone()))
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = video.split_at(video.len() / 2);
    for (i, part) in [a, b].iter().enumerate() {
        let m: HashMap<String, Tensor> = part.iter().cloned().collect();
        candle_core::safetensors::save(
            &m,
            dir.path().join(format!(
                "diffusion_pytorch_model-0000{i}-of-00002.safetensors"
            )),
        )
        .unwrap();
    }
    let cfg = tiny();
    let got = read_wan22_video_dit(dir.path(), &cfg.video_param_shapes()).unwrap();
    assert_eq!(got.len(), 69);
    for (k, v) in &got {
        assert_eq!(max_abs(v, &all[k]), 0.0, "{k}");
    }
    // a shard from another config is named in the error
    let err = read_wan22_video_dit(
        dir.path(),
        &FastWamConfig::from_yaml_file(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/fastwam_libero.yaml"),
        )
        .unwrap()
        .video_param_shapes(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("mis-shaped: mot.mixtures.video.patch_embedding.weight"),
        "{err}"
    );
}

#[test]
fn pt_reader_honours_storage_offsets_of_shared_storages() {
    // offset_views.pt (made by tests/fixtures/fastwam/make_offset_pt.py): two views into one
    // float32 storage of 10 values (i·0.5 − 1), at storage offsets 0 and 6
    let ck = read_checkpoint(&fx("offset_views.pt")).unwrap();
    assert_eq!(ck.step, Some(5));
    let a = ck.tensors["mot.a.weight"].to_vec2::<f32>().unwrap();
    let b = ck.tensors["mot.b.bias"].to_vec1::<f32>().unwrap();
    assert_eq!(a, vec![vec![-1.0, -0.5, 0.0], vec![0.5, 1.0, 1.5]]);
    assert_eq!(b, vec![2.0, 2.5, 3.0, 3.5]);
}
