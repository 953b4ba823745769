//! LTX-Video VAE encoder parity against the GE-Act reference fixture `vae_encode`
//! (tests/fixtures/geact, copied from shared/fixtures/geact; reference 7e007c7, diffusers
//! 0.32.0, f32 CPU). Tolerance: atol = rtol = 1e-4 (the fixture README's), on both the CPU fast
//! conv kernel and the device-generic path; strict loading; the real 0.9.0 key list; bf16.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use robust_wam::nn::kernels::with_generic_kernels;
use robust_wam::wam::fastwam::fixture::compare;
use robust_wam::wam::geact::vae::{LtxVaeConfig, LtxVaeEncoder};
use robust_wam::wam::WamError;

const TOL: f64 = 1e-4;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/geact")
}

fn fixture() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(dir().join("vae_encode.safetensors"), &Device::Cpu).unwrap()
}

/// `u8 / 255 · 2 − 1` in f32.
fn pixels(t: &Tensor) -> Tensor {
    ((t.to_dtype(DType::F32).unwrap() / 255.0).unwrap() * 2.0)
        .unwrap()
        .affine(1.0, -1.0)
        .unwrap()
}

fn load(dtype: DType) -> LtxVaeEncoder {
    LtxVaeEncoder::from_dir(&dir().join("vae"), &Device::Cpu, dtype).unwrap()
}

/// `[B, C, T, h, w]` → `[B, T·h·w, C]` (the pipeline's `_pack_latents`, patch 1).
fn pack(z: &Tensor) -> Tensor {
    let (b, c, t, h, w) = z.dims5().unwrap();
    z.permute((0, 2, 3, 4, 1))
        .unwrap()
        .reshape((b, t * h * w, c))
        .unwrap()
}

/// Every output and intermediate of the fixture, ours against the reference; returns the
/// worst absolute error of the `output.*` tensors.
fn check_all(enc: &LtxVaeEncoder, label: &str) -> f64 {
    let fx = fixture();
    let clip = pixels(&fx["input.clip_uint8"]);
    let frames = pixels(&fx["input.images_uint8"]);
    let t0 = std::time::Instant::now();
    let (post, trace) = enc.encode_traced(&clip).unwrap();
    let t_clip = t0.elapsed();
    let norm = enc.normalize(&post.mean).unwrap();
    let sample = enc.sample(&post, &fx["input.sample_noise"]).unwrap();
    let t0 = std::time::Instant::now();
    let images = enc.encode_frames_normalized_mean(&frames).unwrap();
    let t_frames = t0.elapsed();
    let (lm, ls) = enc.latent_stats().unwrap();
    let mut ours: Vec<(&str, Tensor)> = vec![
        ("output.clip_mean", post.mean.clone()),
        ("output.clip_logvar", post.logvar.clone()),
        ("output.clip_mean_normalised", norm.clone()),
        (
            "output.clip_sample_normalised",
            enc.normalize(&sample).unwrap(),
        ),
        ("output.clip_mean_normalised_packed", pack(&norm)),
        ("output.images_mean_normalised", images),
        ("const.latents_mean", lm),
        ("const.latents_std", ls),
        ("intermediate.encoder_out", trace.encoder_out.clone()),
        ("intermediate.clip.conv_in", trace.conv_in.clone()),
        ("intermediate.clip.mid_block", trace.mid_block.clone()),
    ];
    let names: Vec<String> = (0..trace.down_blocks.len())
        .map(|i| format!("intermediate.clip.down_block.{i}"))
        .collect();
    for (n, t) in names.iter().zip(&trace.down_blocks) {
        ours.push((n, t.clone()));
    }
    let mut failed = vec![];
    let mut worst_out = 0f64;
    for (name, t) in &ours {
        let c = compare(name, t, &fx[*name], TOL).unwrap();
        eprintln!(
            "{label}: {name:40} max abs {:.3e}  max rel {:.3e}",
            c.max_abs, c.max_rel
        );
        if name.starts_with("output.") {
            worst_out = worst_out.max(c.max_abs);
        }
        if !c.pass {
            failed.push(format!("{name}: abs {:.3e}", c.max_abs));
        }
    }
    let fixture_tensors = fx.keys().filter(|k| !k.starts_with("input.")).count();
    assert_eq!(ours.len(), fixture_tensors, "every fixture tensor compared");
    eprintln!(
        "{label}: worst output abs {worst_out:.3e}; clip {t_clip:.2?}, 3 frames {t_frames:.2?}"
    );
    assert!(
        failed.is_empty(),
        "{label}: outside tolerance:\n{}",
        failed.join("\n")
    );
    worst_out
}

#[test]
fn vae_encode_matches_reference_fast_kernels() {
    check_all(&load(DType::F32), "fast");
}

#[test]
fn vae_encode_matches_reference_generic_kernels() {
    with_generic_kernels(|| check_all(&load(DType::F32), "generic"));
}

/// The fixture's weights as a tensor map (encoder, decoder and buffers).
fn weights() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(
        dir().join("vae/diffusion_pytorch_model.safetensors"),
        &Device::Cpu,
    )
    .unwrap()
}

fn fixture_config() -> LtxVaeConfig {
    LtxVaeConfig::from_file(&dir().join("vae/config.json")).unwrap()
}

#[test]
fn strict_loading_names_every_problem() {
    let cfg = fixture_config();
    let dev = Device::Cpu;
    let mut map = weights();
    assert!(map.keys().any(|k| k.starts_with("decoder.")));
    LtxVaeEncoder::from_tensors(&cfg, &map, "fixture", &dev, DType::F32)
        .expect("decoder keys are ignored");
    map.remove("encoder.down_blocks.1.conv_out.norm3.bias");
    map.insert(
        "encoder.mid_block.resnets.0.conv2.conv.weight".into(),
        Tensor::zeros((16, 16, 3, 3, 1), DType::F32, &dev).unwrap(),
    );
    map.insert(
        "encoder.mid_block.resnets.1.conv1.conv.weight".into(),
        Tensor::zeros((16, 16, 3, 3, 3), DType::F32, &dev).unwrap(),
    );
    let err = LtxVaeEncoder::from_tensors(&cfg, &map, "broken.safetensors", &dev, DType::F32)
        .unwrap_err();
    assert!(matches!(err, WamError::CheckpointMismatch { .. }), "{err}");
    let e = err.to_string();
    eprintln!("{e}");
    assert!(e.contains("broken.safetensors"), "{e}");
    assert!(
        e.contains("missing: encoder.down_blocks.1.conv_out.norm3.bias [8]"),
        "{e}"
    );
    assert!(
        e.contains(
            "mis-shaped: encoder.mid_block.resnets.0.conv2.conv.weight is [16, 16, 3, 3, 1], \
             the config expects [16, 16, 3, 3, 3]"
        ),
        "{e}"
    );
    assert!(
        e.contains("unexpected: encoder.mid_block.resnets.1.conv1.conv.weight"),
        "{e}"
    );
    let mut map = weights();
    map.remove("latents_std");
    let e = LtxVaeEncoder::from_tensors(&cfg, &map, "f", &dev, DType::F32)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing: latents_std [16]"), "{e}");
}

#[test]
fn from_dir_reads_shards_and_refuses_a_bad_config() {
    let tmp = tempfile::tempdir().unwrap();
    let map = weights();
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    let mut weight_map = serde_json::Map::new();
    for (i, (k, t)) in map.iter().enumerate() {
        let (part, file) = if i % 2 == 0 {
            (&mut a, "part-00001.safetensors")
        } else {
            (&mut b, "part-00002.safetensors")
        };
        part.insert(k.clone(), t.clone());
        weight_map.insert(k.clone(), file.into());
    }
    candle_core::safetensors::save(&a, tmp.path().join("part-00001.safetensors")).unwrap();
    candle_core::safetensors::save(&b, tmp.path().join("part-00002.safetensors")).unwrap();
    let index = serde_json::json!({"metadata": {}, "weight_map": weight_map});
    std::fs::write(
        tmp.path()
            .join("diffusion_pytorch_model.safetensors.index.json"),
        index.to_string(),
    )
    .unwrap();
    std::fs::copy(
        dir().join("vae/config.json"),
        tmp.path().join("config.json"),
    )
    .unwrap();
    let sharded = LtxVaeEncoder::from_dir(tmp.path(), &Device::Cpu, DType::F32).unwrap();
    let frames = pixels(&fixture()["input.images_uint8"]);
    let want = fixture()["output.images_mean_normalised"].clone();
    let got = sharded.encode_frames_normalized_mean(&frames).unwrap();
    assert!(compare("sharded", &got, &want, TOL).unwrap().pass);

    let mut js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir().join("vae/config.json")).unwrap())
            .unwrap();
    js["layers_per_block"] = serde_json::json!([1, 1, 1, 1]);
    std::fs::write(tmp.path().join("config.json"), js.to_string()).unwrap();
    let e = LtxVaeEncoder::from_dir(tmp.path(), &Device::Cpu, DType::F32)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("config.json") && e.contains("layers_per_block = [1, 1, 1, 1]"),
        "{e}"
    );
    std::fs::remove_file(
        tmp.path()
            .join("diffusion_pytorch_model.safetensors.index.json"),
    )
    .unwrap();
    std::fs::copy(
        dir().join("vae/config.json"),
        tmp.path().join("config.json"),
    )
    .unwrap();
    let e = LtxVaeEncoder::from_dir(tmp.path(), &Device::Cpu, DType::F32)
        .unwrap_err()
        .to_string();
    assert!(e.contains("diffusion_pytorch_model.safetensors"), "{e}");
}

#[test]
fn input_shapes_are_checked() {
    let enc = load(DType::F32);
    let dev = Device::Cpu;
    let z = |s: &[usize]| Tensor::zeros(s, DType::F32, &dev).unwrap();
    for (shape, want) in [
        (vec![1, 3, 8, 64, 96], "T×H×W = 8×64×96"),
        (vec![1, 3, 9, 48, 96], "multiples of 32"),
        (vec![1, 4, 9, 64, 96], "[N, 3, T, H, W]"),
        (vec![3, 64, 96], "[N, 3, T, H, W]"),
    ] {
        let e = enc.encode(&z(&shape)).unwrap_err().to_string();
        assert!(e.contains(want), "{shape:?}: {e}");
    }
    let e = enc
        .encode_frames_normalized_mean(&z(&[2, 3, 1, 64, 96]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("frames must be [N, 3, H, W]"), "{e}");
    let post = enc.encode(&z(&[1, 3, 1, 64, 96])).unwrap();
    assert_eq!(post.mean.dims(), &[1, 16, 1, 2, 3]);
    let e = enc
        .sample(&post, &z(&[1, 16, 2, 2, 3]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("noise has shape [1, 16, 2, 2, 3]"), "{e}");
}

#[test]
fn real_ltx_0_9_0_encoder_keys_shapes_and_parameter_count() {
    let js: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir().join("real_config_param_shapes.json")).unwrap(),
    )
    .unwrap();
    let vae = &js["vae_ltx_0.9.0_encoder"];
    let want: BTreeMap<String, Vec<usize>> = vae["keys"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| {
            let s = v
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            (k.clone(), s)
        })
        .collect();
    let cfg = LtxVaeConfig::ltx_0_9_0();
    cfg.validate().unwrap();
    // The JSON's config is the 0.9.0 config.json (decoder keys and all): it must parse to ours.
    let parsed: LtxVaeConfig = serde_json::from_value(vae["config"].clone()).unwrap();
    assert_eq!(parsed, cfg);
    let got = cfg.param_shapes();
    assert_eq!(got, want);
    let n = vae["num_params_encoder"].as_u64().unwrap() as usize;
    assert_eq!(n, 180_404_353);
    let with_buffers: usize = got.values().map(|s| s.iter().product::<usize>()).sum();
    eprintln!(
        "LTX 0.9.0 encoder: {} tensors, {} encoder parameters (+ {} buffer values); JSON says {n}",
        got.len(),
        cfg.num_encoder_params(),
        with_buffers - cfg.num_encoder_params()
    );
    assert_eq!(cfg.num_encoder_params(), n);
    assert_eq!((cfg.temporal_factor(), cfg.spatial_factor()), (8, 32));
    assert_eq!(cfg.latent_grid(9, 256, 256).unwrap(), (2, 8, 8));
}

/// bf16 convs (norms in f32) against the f32 encoder on the fixture clip and frames.
/// Measured on this fixture (CPU): `max |bf16 − f32| / max |f32|` is 1.0e-2 (frames) to 1.8e-2
/// (clip logvar), max abs ≤ 3.3e-2; the bound BF16_REL = 5e-2 leaves under 3× headroom.
const BF16_REL: f64 = 5e-2;

#[test]
fn bf16_stays_close_to_f32() {
    let fx = fixture();
    let clip = pixels(&fx["input.clip_uint8"]);
    let frames = pixels(&fx["input.images_uint8"]);
    let (e32, e16) = (load(DType::F32), load(DType::BF16));
    let (p32, p16) = (e32.encode(&clip).unwrap(), e16.encode(&clip).unwrap());
    assert_eq!(p16.mean.dtype(), DType::BF16);
    let n32 = e32.normalize(&p32.mean).unwrap();
    let n16 = e16.normalize(&p16.mean).unwrap();
    let f32_ = e32.encode_frames_normalized_mean(&frames).unwrap();
    let f16_ = e16.encode_frames_normalized_mean(&frames).unwrap();
    for (name, a, b) in [
        ("clip mean", &p16.mean, &p32.mean),
        ("clip logvar", &p16.logvar, &p32.logvar),
        ("clip normalised mean", &n16, &n32),
        ("frames normalised mean", &f16_, &f32_),
    ] {
        let c = compare(name, a, b, TOL).unwrap();
        eprintln!(
            "bf16 vs f32: {name:24} max abs {:.3e}  max rel {:.3e}",
            c.max_abs, c.max_rel
        );
        assert!(c.max_rel < BF16_REL, "{name}: {:.3e}", c.max_rel);
    }
}
