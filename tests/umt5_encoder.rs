//! Parity of the candle umT5 encoder with FastWAM's `WanTextEncoder` on the tiny fixture
//! (`tests/fixtures/umt5/`, see its README): f32 within 1e-4, bf16 within 0.1, plus strict
//! loading, the transformers key layout, and a synthetic config with other widths.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::max_abs;
use robust_wam::text::{
    expected_tensors, relative_position_bucket, wan_to_hf, zero_padded_rows, KeyLayout, TextError,
    Umt5Config, Umt5Encoder, Umt5Weights,
};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixture(name: &str) -> PathBuf {
    common::fixture("umt5", name)
}

fn cases() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(
        fixture("cases.safetensors"),
        &Device::Cpu,
    )?)
}

fn load(file: &str, dtype: DType) -> Result<Umt5Encoder> {
    let w = Umt5Weights::open(&fixture(file))?;
    assert_eq!(w.layout(), KeyLayout::Wan);
    assert_eq!(w.config(), &Umt5Config::tiny());
    Ok(w.load(dtype, &Device::Cpu)?)
}

const CASES: [&str; 4] = ["pad128", "short", "long", "prompts"];

#[test]
fn f32_matches_reference_on_every_case() -> Result<()> {
    let c = cases()?;
    let enc = load("model.safetensors", DType::F32)?;
    for case in CASES {
        let ids = &c[&format!("{case}.input_ids")];
        let mask = c.get(&format!("{case}.attention_mask"));
        let out = enc.forward(ids, mask)?;
        let err = max_abs(&out, &c[&format!("{case}.last_hidden_state")]);
        println!("{case}: f32 last_hidden_state max |Δ| = {err:.3e}");
        assert!(err <= 1e-4, "{case}: last_hidden_state off by {err}");
        if let Some(mask) = mask {
            let ctx = zero_padded_rows(&out, mask)?;
            let err = max_abs(&ctx, &c[&format!("{case}.context")]);
            println!("{case}: f32 context max |Δ| = {err:.3e}");
            assert!(err <= 1e-4, "{case}: context off by {err}");
            // encode() is the same post-processing; padded rows are exactly zero.
            let ctx2 = enc.encode(ids, mask)?;
            assert_eq!(max_abs(&ctx, &ctx2), 0.0);
        }
    }
    Ok(())
}

#[test]
fn f32_hidden_states_and_position_bias_per_block() -> Result<()> {
    let c = cases()?;
    let enc = load("model.safetensors", DType::F32)?;
    let (_, hidden) =
        enc.forward_hidden_states(&c["short.input_ids"], Some(&c["short.attention_mask"]))?;
    assert_eq!(hidden.len(), 3);
    for (k, h) in hidden.iter().enumerate() {
        let err = max_abs(h, &c[&format!("short.hidden_states.{k}")]);
        println!("short.hidden_states.{k}: max |Δ| = {err:.3e}");
        assert!(err <= 1e-4, "hidden state {k} off by {err}");
    }
    for i in 0..2 {
        let bias = enc.position_bias(i, 12)?;
        let err = max_abs(&bias, &c[&format!("short.position_bias.{i}")]);
        assert_eq!(err, 0.0, "position bias of block {i}");
    }
    assert!(enc.position_bias(2, 12).is_err());
    Ok(())
}

#[test]
fn buckets_match_reference_for_minus_300_to_300() -> Result<()> {
    let c = cases()?;
    let rel = c["buckets.rel_pos"].to_vec1::<i64>()?;
    let want = c["buckets.bucket"].to_vec1::<i64>()?;
    assert_eq!(rel.len(), 601);
    for (r, b) in rel.iter().zip(&want) {
        assert_eq!(relative_position_bucket(*r, 32, 128) as i64, *b, "rel {r}");
    }
    Ok(())
}

#[test]
fn bf16_matches_reference_bf16() -> Result<()> {
    let c = cases()?;
    let enc = load("model_bf16.safetensors", DType::BF16)?;
    assert_eq!(enc.dtype(), DType::BF16);
    let mut worst = 0f32;
    for case in CASES {
        let ids = &c[&format!("{case}.input_ids")];
        let mask = c.get(&format!("{case}.attention_mask"));
        let out = enc.forward(ids, mask)?;
        assert_eq!(out.dtype(), DType::BF16);
        let vs_bf16 = max_abs(&out, &c[&format!("{case}.bf16.last_hidden_state")]);
        let vs_f32 = max_abs(&out, &c[&format!("{case}.last_hidden_state")]);
        println!(
            "{case}: bf16 port vs reference bf16 {vs_bf16:.3e}, vs reference f32 {vs_f32:.3e}"
        );
        assert!(vs_bf16 <= 0.1, "{case}: bf16 off by {vs_bf16}");
        worst = worst.max(vs_bf16);
        if let Some(mask) = mask {
            let ctx = zero_padded_rows(&out, mask)?;
            let err = max_abs(&ctx, &c[&format!("{case}.bf16.context")]);
            assert!(err <= 0.1, "{case}: bf16 context off by {err}");
        }
    }
    println!("bf16 worst max |Δ| vs reference bf16: {worst:.3e}");
    Ok(())
}

#[test]
fn f32_port_fed_bf16_weights_is_within_bf16_tolerance() -> Result<()> {
    let c = cases()?;
    let enc = load("model_bf16.safetensors", DType::F32)?;
    let out = enc.forward(&c["pad128.input_ids"], Some(&c["pad128.attention_mask"]))?;
    let err = max_abs(&out, &c["pad128.last_hidden_state"]);
    println!("pad128: f32 compute from bf16 weights vs reference f32 {err:.3e}");
    assert!(err <= 0.1);
    Ok(())
}

/// Write `tensors` as a safetensors file in `dir`.
fn write_st(dir: &Path, name: &str, tensors: &HashMap<String, Tensor>) -> Result<PathBuf> {
    let p = dir.join(name);
    candle_core::safetensors::save(tensors, &p)?;
    Ok(p)
}

fn fixture_tensors() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(
        fixture("model.safetensors"),
        &Device::Cpu,
    )?)
}

#[test]
fn transformers_key_names_load_and_agree() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let wan = fixture_tensors()?;
    let mut hf = HashMap::new();
    for (k, v) in &wan {
        hf.insert(
            wan_to_hf(k).expect("every fixture key has an HF name"),
            v.clone(),
        );
    }
    // The tied copy transformers may also save.
    hf.insert(
        "encoder.embed_tokens.weight".into(),
        wan["token_embedding.weight"].clone(),
    );
    write_st(dir.path(), "model.safetensors", &hf)?;
    std::fs::write(
        dir.path().join("config.json"),
        std::fs::read(fixture("config.json"))?,
    )?;
    let w = Umt5Weights::open(dir.path())?;
    assert_eq!(w.layout(), KeyLayout::Transformers);
    let enc = w.load(DType::F32, &Device::Cpu)?;
    let c = cases()?;
    let out = enc.forward(&c["pad128.input_ids"], Some(&c["pad128.attention_mask"]))?;
    let err = max_abs(&out, &c["pad128.last_hidden_state"]);
    assert!(err <= 1e-4, "HF-named load off by {err}");
    Ok(())
}

#[test]
fn strict_loading_names_missing_unexpected_and_misshaped() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let mut t = fixture_tensors()?;
    t.remove("blocks.1.ffn.fc2.weight");
    t.insert(
        "decoder.lm_head.weight".into(),
        Tensor::zeros((2, 2), DType::F32, &Device::Cpu)?,
    );
    t.insert(
        "blocks.0.attn.o.weight".into(),
        Tensor::zeros((64, 32), DType::F32, &Device::Cpu)?,
    );
    let p = write_st(dir.path(), "bad.safetensors", &t)?;
    let err = Umt5Weights::open(&p).unwrap_err();
    let msg = err.to_string();
    println!("{msg}");
    assert!(matches!(err, TextError::KeyMismatch { .. }));
    assert!(
        msg.contains("missing: blocks.1.ffn.fc2.weight [64, 128]"),
        "{msg}"
    );
    assert!(
        msg.contains("unexpected: decoder.lm_head.weight [2, 2]"),
        "{msg}"
    );
    assert!(
        msg.contains("blocks.0.attn.o.weight: file [64, 32], expected [64, 64]"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn declared_config_must_match_the_shapes() -> Result<()> {
    let dir = tempfile::tempdir()?;
    write_st(dir.path(), "model.safetensors", &fixture_tensors()?)?;
    let mut cfg = Umt5Config::tiny();
    cfg.num_layers = 3;
    std::fs::write(dir.path().join("config.json"), serde_json::to_string(&cfg)?)?;
    // A config.json that is not umT5's (e.g. a Wan DiT folder) is ignored, not misread.
    let msg = match Umt5Weights::open(dir.path()) {
        Ok(_) => String::from("ok"),
        Err(e) => e.to_string(),
    };
    // Wan's argument form without model_type is only recognised under `wan_text_encoder`.
    assert_eq!(msg, "ok");
    std::fs::write(
        dir.path().join("config.json"),
        serde_json::json!({ "wan_text_encoder": cfg }).to_string(),
    )?;
    let msg = Umt5Weights::open(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("missing: blocks.2.norm1.weight"), "{msg}");
    Ok(())
}

/// A config the reference also accepts but the fixture does not exercise: attention width ≠
/// d_model, 16 buckets, 3 layers. The candle pass is checked against an independent, plain-Rust
/// evaluation of the spec (ARCHITECTURE §3) on seeded random weights.
#[test]
fn synthetic_config_with_other_widths_matches_a_naive_reference() -> Result<()> {
    synthetic_case(false, false)
}

/// Wan's `shared_pos = true` (one encoder-wide bias table), under Wan names and under
/// transformers' T5 names (the table in block 0 only).
#[test]
fn synthetic_shared_position_bias_matches_a_naive_reference() -> Result<()> {
    synthetic_case(true, false)?;
    synthetic_case(true, true)
}

fn synthetic_case(shared_pos: bool, hf_names: bool) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let cfg = Umt5Config {
        vocab: 50,
        dim: 24,
        dim_attn: 40,
        dim_ffn: 36,
        num_heads: 5,
        num_layers: 3,
        num_buckets: 16,
        shared_pos,
        max_dist: 128,
        eps: 1e-6,
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let mut weights: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
    let mut tensors = HashMap::new();
    for (name, shape) in expected_tensors(&cfg) {
        let n: usize = shape.iter().product();
        let vals: Vec<f32> = if name.contains("norm") {
            (0..n).map(|_| rng.gen_range(0.8..1.2)).collect()
        } else {
            (0..n).map(|_| rng.gen_range(-0.5..0.5)).collect()
        };
        tensors.insert(
            name.clone(),
            Tensor::from_vec(vals.clone(), shape.clone(), &Device::Cpu)?,
        );
        weights.insert(name, (shape, vals));
    }
    let dir = tempfile::tempdir()?;
    let p = write_st(dir.path(), "synthetic.safetensors", &tensors)?;
    let w = Umt5Weights::open(&p)?;
    assert_eq!(w.config(), &cfg, "config inferred from shapes");
    let enc = w.load(DType::F32, &Device::Cpu)?;
    let (b, l) = (2usize, 140usize); // l > 128 reaches the clamped buckets
    let ids: Vec<u32> = (0..b * l)
        .map(|_| rng.gen_range(0..cfg.vocab as u32))
        .collect();
    let valid = [l, 37];
    let mask: Vec<u32> = (0..b * l)
        .map(|i| u32::from(i % l < valid[i / l]))
        .collect();
    let ids_t = Tensor::from_vec(ids.clone(), (b, l), &Device::Cpu)?;
    let mask_t = Tensor::from_vec(mask.clone(), (b, l), &Device::Cpu)?;
    let out = enc.forward(&ids_t, Some(&mask_t))?;
    let want = naive_forward(&cfg, &weights, &ids, &mask, b, l);
    let want = Tensor::from_vec(want, (b, l, cfg.dim), &Device::Cpu)?;
    let err = max_abs(&out, &want);
    println!("synthetic config (shared_pos {shared_pos}, HF names {hf_names}): candle vs naive max |Δ| = {err:.3e}");
    assert!(err <= 1e-4, "synthetic config off by {err}");
    Ok(())
}

/// Spec-by-the-letter f64 evaluation (slow loops, no candle).
fn naive_forward(
    cfg: &Umt5Config,
    w: &HashMap<String, (Vec<usize>, Vec<f32>)>,
    ids: &[u32],
    mask: &[u32],
    b: usize,
    l: usize,
) -> Vec<f32> {
    let get = |n: &str| &w[n].1;
    let d = cfg.dim;
    let rms = |x: &[f64], wt: &[f32]| -> Vec<f64> {
        let ms = x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64;
        let r = 1.0 / (ms + cfg.eps).sqrt();
        x.iter().zip(wt).map(|(v, g)| v * r * *g as f64).collect()
    };
    // y[o] = Σ_i W[o, i] x[i]
    let matvec = |wt: &[f32], rows: usize, x: &[f64]| -> Vec<f64> {
        let cols = x.len();
        (0..rows)
            .map(|o| (0..cols).map(|i| wt[o * cols + i] as f64 * x[i]).sum())
            .collect()
    };
    let gelu = |x: f64| {
        0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
    };
    let mut out = Vec::with_capacity(b * l * d);
    for bi in 0..b {
        let emb = get("token_embedding.weight");
        let mut xs: Vec<Vec<f64>> = (0..l)
            .map(|t| {
                let id = ids[bi * l + t] as usize;
                emb[id * d..(id + 1) * d]
                    .iter()
                    .map(|v| *v as f64)
                    .collect()
            })
            .collect();
        for i in 0..cfg.num_layers {
            let p = format!("blocks.{i}");
            let h: Vec<Vec<f64>> = xs
                .iter()
                .map(|x| rms(x, get(&format!("{p}.norm1.weight"))))
                .collect();
            let proj = |n: &str| -> Vec<Vec<f64>> {
                h.iter()
                    .map(|x| matvec(get(&format!("{p}.attn.{n}.weight")), cfg.dim_attn, x))
                    .collect()
            };
            let (q, k, v) = (proj("q"), proj("k"), proj("v"));
            let table = if cfg.shared_pos {
                get("pos_embedding.embedding.weight")
            } else {
                get(&format!("{p}.pos_embedding.embedding.weight"))
            };
            let hd = cfg.head_dim();
            let mut merged = vec![vec![0f64; cfg.dim_attn]; l];
            for head in 0..cfg.num_heads {
                for qi in 0..l {
                    let mut s = vec![0f64; l];
                    for kj in 0..l {
                        let dot: f64 = (0..hd)
                            .map(|c| q[qi][head * hd + c] * k[kj][head * hd + c])
                            .sum();
                        let bucket = relative_position_bucket(
                            kj as i64 - qi as i64,
                            cfg.num_buckets,
                            cfg.max_dist,
                        );
                        s[kj] = if mask[bi * l + kj] == 0 {
                            f64::NEG_INFINITY
                        } else {
                            dot + table[bucket * cfg.num_heads + head] as f64
                        };
                    }
                    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for c in 0..hd {
                        merged[qi][head * hd + c] =
                            (0..l).map(|kj| e[kj] / z * v[kj][head * hd + c]).sum();
                    }
                }
            }
            for t in 0..l {
                let o = matvec(get(&format!("{p}.attn.o.weight")), d, &merged[t]);
                for c in 0..d {
                    xs[t][c] += o[c];
                }
                let h2 = rms(&xs[t], get(&format!("{p}.norm2.weight")));
                let g = matvec(get(&format!("{p}.ffn.gate.0.weight")), cfg.dim_ffn, &h2);
                let f = matvec(get(&format!("{p}.ffn.fc1.weight")), cfg.dim_ffn, &h2);
                let inner: Vec<f64> = f.iter().zip(&g).map(|(a, g)| a * gelu(*g)).collect();
                let o = matvec(get(&format!("{p}.ffn.fc2.weight")), d, &inner);
                for c in 0..d {
                    xs[t][c] += o[c];
                }
            }
        }
        for x in &xs {
            out.extend(rms(x, get("norm.weight")).iter().map(|v| *v as f32));
        }
    }
    out
}

/// Wan's own checkpoint is a `.pth` state dict: write the fixture's weights as one (with our
/// torch.save writer) and load it through the same strict path.
#[test]
fn wan_pth_state_dict_loads_and_agrees() -> Result<()> {
    use robust_wam::torch_pt::{torch_save_bytes, PtDType, PtTensor};
    let t = fixture_tensors()?;
    let mut names: Vec<&String> = t.keys().collect();
    names.sort();
    let pts: Vec<(String, PtTensor)> = names
        .iter()
        .map(|n| {
            let v = t[*n].flatten_all()?.to_vec1::<f32>()?;
            Ok((
                (*n).clone(),
                PtTensor {
                    dtype: PtDType::F32,
                    shape: t[*n].dims().to_vec(),
                    data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                },
            ))
        })
        .collect::<Result<_>>()?;
    let refs: Vec<(&str, &PtTensor)> = pts.iter().map(|(n, p)| (n.as_str(), p)).collect();
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("models_t5_umt5-xxl-enc-bf16.pth");
    std::fs::write(&p, torch_save_bytes(&refs, "archive", &"1".repeat(40))?)?;
    let w = Umt5Weights::open(dir.path())?;
    assert_eq!(w.files(), &[p]);
    let enc = w.load(DType::F32, &Device::Cpu)?;
    let c = cases()?;
    let out = enc.forward(&c["short.input_ids"], Some(&c["short.attention_mask"]))?;
    let err = max_abs(&out, &c["short.last_hidden_state"]);
    assert!(err <= 1e-4, ".pth load off by {err}");
    Ok(())
}

/// transformers-style shards in a folder load as one checkpoint.
#[test]
fn sharded_safetensors_folder_loads() -> Result<()> {
    let t = fixture_tensors()?;
    let (mut a, mut b) = (HashMap::new(), HashMap::new());
    for (i, (k, v)) in t.iter().enumerate() {
        if i % 2 == 0 {
            a.insert(k.clone(), v.clone());
        } else {
            b.insert(k.clone(), v.clone());
        }
    }
    let dir = tempfile::tempdir()?;
    write_st(dir.path(), "model-00001-of-00002.safetensors", &a)?;
    write_st(dir.path(), "model-00002-of-00002.safetensors", &b)?;
    let w = Umt5Weights::open(dir.path())?;
    assert_eq!(w.files().len(), 2);
    let enc = w.load(DType::F32, &Device::Cpu)?;
    let c = cases()?;
    let out = enc.forward(&c["short.input_ids"], Some(&c["short.attention_mask"]))?;
    assert!(max_abs(&out, &c["short.last_hidden_state"]) <= 1e-4);
    // A file that is not safetensors is named.
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}      ")?;
    let msg = Umt5Weights::open(&junk).unwrap_err().to_string();
    assert!(
        msg.contains("junk.safetensors") && msg.contains("bad header JSON"),
        "{msg}"
    );
    Ok(())
}
