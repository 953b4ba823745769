//! Parity of the candle T5 v1.1 encoder (GE-Act's text encoder, `google/t5-v1_1-xxl` as in
//! LTX-Video's `text_encoder/`) with transformers' `T5EncoderModel` on the tiny fixture
//! (`tests/fixtures/t5/`, made by `scripts/gen_t5_fixture.py`, see its README): token ids and
//! masks exact, states within atol 1e-5 + rtol 1e-4 (f32) and 0.1 (bf16), strict loading,
//! sharded folders, and the XXL key/shape list against transformers' own.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use common::max_abs;
use robust_wam::text::{
    expected_hf_tensors, read_geact_cache, write_cache_safetensors, write_geact_cache,
    EncoderFamily, GeActTextEncoder, KeyLayout, T5Config, TextEmbedding, TextError, Umt5Tokenizer,
    Umt5Weights, GEACT_MAX_LEN,
};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixture(name: &str) -> PathBuf {
    common::fixture("t5", name)
}

fn tiny() -> PathBuf {
    fixture("tiny")
}

fn cases() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(
        fixture("encode.safetensors"),
        &Device::Cpu,
    )?)
}

fn meta() -> Result<serde_json::Value> {
    Ok(serde_json::from_str(&std::fs::read_to_string(fixture(
        "encode.json",
    ))?)?)
}

const CASES: [&str; 4] = ["empty", "single", "batch", "long"];

fn prompts(meta: &serde_json::Value, case: &str) -> Vec<String> {
    meta["cases"][case]["prompts"]
        .as_array()
        .expect("prompts")
        .iter()
        .map(|p| p.as_str().expect("prompt").to_string())
        .collect()
}

/// `max |a − b| / (atol + rtol·|b|)` ≤ 1 means within tolerance, as `torch.allclose`.
fn allclose_ratio(a: &Tensor, b: &Tensor, atol: f64, rtol: f64) -> f32 {
    let a = a.to_dtype(DType::F32).unwrap();
    let b = b.to_dtype(DType::F32).unwrap();
    let diff = (&a - &b).unwrap().abs().unwrap();
    let tol = ((b.abs().unwrap() * rtol).unwrap() + atol).unwrap();
    (diff / tol)
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn tiny_config() -> T5Config {
    T5Config {
        vocab: 106,
        dim: 32,
        dim_attn: 32,
        dim_ffn: 64,
        num_heads: 4,
        num_layers: 3,
        num_buckets: 32,
        shared_pos: true,
        max_dist: 128,
        eps: 1e-6,
    }
}

#[test]
fn tiny_config_json_is_read_as_t5() -> Result<()> {
    let w = Umt5Weights::open(&tiny())?;
    assert_eq!(w.layout(), KeyLayout::Transformers);
    assert_eq!(w.config(), &tiny_config());
    assert_eq!(w.config().family(), EncoderFamily::T5);
    assert!(w.ignored().is_empty());
    Ok(())
}

#[test]
fn token_ids_and_masks_match_transformers_exactly() -> Result<()> {
    let c = cases()?;
    let m = meta()?;
    let tok = Umt5Tokenizer::open_t5(&tiny(), GEACT_MAX_LEN)?;
    for case in CASES {
        let p = prompts(&m, case);
        let t = tok.encode(&p)?;
        let (ids, mask) = t.to_tensors(&Device::Cpu)?;
        let want_ids = c[&format!("{case}.input_ids")].to_dtype(DType::U32)?;
        let want_mask = c[&format!("{case}.attention_mask")].to_dtype(DType::U32)?;
        assert_eq!(
            ids.to_vec2::<u32>()?,
            want_ids.to_vec2::<u32>()?,
            "{case}: ids"
        );
        assert_eq!(
            mask.to_vec2::<u32>()?,
            want_mask.to_vec2::<u32>()?,
            "{case}: mask"
        );
        let want_before: Vec<usize> = m["cases"][case]["n_before_truncation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        assert_eq!(t.n_before_truncation, want_before, "{case}");
    }
    // The empty caption (GE-Act's unconditional one) is `</s>` alone, the long one keeps `</s>`.
    let t = tok.encode(&["".to_string()])?;
    assert_eq!(&t.ids[..2], &[1, 0]);
    assert_eq!(t.n_valid, vec![1]);
    let long = prompts(&m, "long");
    let t = tok.encode(&long)?;
    assert!(t.truncated(0));
    assert_eq!(t.ids[GEACT_MAX_LEN - 1], 1);
    Ok(())
}

#[test]
fn f32_states_match_transformers() -> Result<()> {
    let c = cases()?;
    let m = meta()?;
    let enc = GeActTextEncoder::open(&tiny(), None, GEACT_MAX_LEN, DType::F32, &Device::Cpu)?;
    for case in CASES {
        // GE-Act's call: no attention mask into the encoder, padded rows kept.
        let out = enc.encode(&prompts(&m, case))?;
        let want = &c[&format!("{case}.states")];
        let err = max_abs(&out.states, want);
        let ratio = allclose_ratio(&out.states, want, 1e-5, 1e-4);
        println!("{case}: f32 unmasked states max |Δ| = {err:.3e} (allclose ratio {ratio:.3})");
        assert!(ratio <= 1.0, "{case}: states off by {err}");
        // The masked call (diffusers-style), for completeness.
        let ids = c[&format!("{case}.input_ids")].clone();
        let mask = c[&format!("{case}.attention_mask")].clone();
        let masked = enc.encoder().forward(&ids, Some(&mask))?;
        let want = &c[&format!("{case}.masked_last_hidden_state")];
        let err = max_abs(&masked, want);
        let ratio = allclose_ratio(&masked, want, 1e-5, 1e-4);
        println!("{case}: f32 masked last_hidden_state max |Δ| = {err:.3e} (ratio {ratio:.3})");
        assert!(ratio <= 1.0, "{case}: masked states off by {err}");
    }
    Ok(())
}

#[test]
fn bf16_states_are_close_to_f32_and_to_transformers_bf16() -> Result<()> {
    let c = cases()?;
    let m = meta()?;
    let enc = GeActTextEncoder::open(&tiny(), None, GEACT_MAX_LEN, DType::BF16, &Device::Cpu)?;
    for case in CASES {
        let out = enc.encode(&prompts(&m, case))?;
        assert_eq!(out.states.dtype(), DType::BF16);
        let vs_f32 = max_abs(&out.states, &c[&format!("{case}.states")]);
        let vs_bf16 = max_abs(&out.states, &c[&format!("{case}.states_bf16")]);
        let ref_gap = m["cases"][case]["bf16_vs_f32_max_abs"].as_f64().unwrap();
        println!(
            "{case}: bf16 vs f32 reference {vs_f32:.3e} (transformers bf16 vs f32 {ref_gap:.3e}), \
             vs transformers bf16 {vs_bf16:.3e}"
        );
        assert!(vs_f32 <= 0.1, "{case}: bf16 off f32 by {vs_f32}");
        assert!(
            vs_bf16 <= 0.08,
            "{case}: bf16 off transformers bf16 by {vs_bf16}"
        );
    }
    Ok(())
}

#[test]
fn xxl_key_list_matches_transformers() -> Result<()> {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("t5_v1_1_xxl_keys.json"))?)?;
    let want: Vec<(String, Vec<usize>)> = v["tensors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            (
                e[0].as_str().unwrap().to_string(),
                e[1].as_array()
                    .unwrap()
                    .iter()
                    .map(|d| d.as_u64().unwrap() as usize)
                    .collect(),
            )
        })
        .collect();
    let cfg = T5Config::xxl_v1_1();
    let mut got = expected_hf_tensors(&cfg);
    let mut want_sorted = want.clone();
    got.sort();
    want_sorted.sort();
    assert_eq!(got, want_sorted);
    assert_eq!(
        cfg.num_params() as u64,
        v["num_params"].as_u64().unwrap(),
        "parameter count"
    );
    Ok(())
}

/// Write `tensors` as safetensors shards of at most `per_shard` tensors plus an index, in `dir`.
fn write_sharded(dir: &Path, tensors: &HashMap<String, Tensor>, per_shard: usize) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    let chunks: Vec<_> = names.chunks(per_shard).collect();
    let n = chunks.len();
    let mut weight_map = serde_json::Map::new();
    for (i, chunk) in chunks.iter().enumerate() {
        let file = format!("model-{:05}-of-{n:05}.safetensors", i + 1);
        let part: HashMap<String, Tensor> = chunk
            .iter()
            .map(|k| ((*k).clone(), tensors[*k].clone()))
            .collect();
        candle_core::safetensors::save(&part, dir.join(&file))?;
        for k in chunk.iter() {
            weight_map.insert((*k).clone(), file.clone().into());
        }
    }
    let index = serde_json::json!({"metadata": {"total_size": 0}, "weight_map": weight_map});
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        serde_json::to_string(&index)?,
    )?;
    Ok(())
}

fn tiny_tensors() -> Result<HashMap<String, Tensor>> {
    Ok(candle_core::safetensors::load(
        tiny().join("model.safetensors"),
        &Device::Cpu,
    )?)
}

#[test]
fn sharded_ltx_layout_loads_like_the_single_file() -> Result<()> {
    // LTX-Video's layout: text_encoder/{config.json, model.safetensors.index.json, shards} and
    // tokenizer/tokenizer.json beside it.
    let root = tempfile::tempdir()?;
    let te = root.path().join("text_encoder");
    let tk = root.path().join("tokenizer");
    std::fs::create_dir_all(&te)?;
    std::fs::create_dir_all(&tk)?;
    std::fs::copy(tiny().join("config.json"), te.join("config.json"))?;
    std::fs::copy(tiny().join("tokenizer.json"), tk.join("tokenizer.json"))?;
    write_sharded(&te, &tiny_tensors()?, 7)?;
    let w = Umt5Weights::open(&te)?;
    assert_eq!(w.files().len(), 5);
    assert_eq!(w.config(), &tiny_config());
    let m = meta()?;
    let a = GeActTextEncoder::open(&te, None, GEACT_MAX_LEN, DType::F32, &Device::Cpu)?;
    let b = GeActTextEncoder::open(&tiny(), None, GEACT_MAX_LEN, DType::F32, &Device::Cpu)?;
    let p = prompts(&m, "batch");
    assert_eq!(max_abs(&a.encode(&p)?.states, &b.encode(&p)?.states), 0.0);
    // A shard the index lists but the folder lacks is named.
    std::fs::remove_file(te.join("model-00003-of-00005.safetensors"))?;
    let e = Umt5Weights::open(&te).unwrap_err().to_string();
    assert!(e.contains("model-00003-of-00005.safetensors"), "{e}");
    Ok(())
}

fn strict_error(tensors: &HashMap<String, Tensor>) -> String {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(tiny().join("config.json"), dir.path().join("config.json")).unwrap();
    candle_core::safetensors::save(tensors, dir.path().join("model.safetensors")).unwrap();
    match Umt5Weights::open(dir.path()) {
        Ok(_) => panic!("loaded broken weights"),
        Err(e) => {
            assert!(matches!(e, TextError::KeyMismatch { .. }), "{e}");
            e.to_string()
        }
    }
}

#[test]
fn strict_loading_names_missing_unexpected_and_misshaped() -> Result<()> {
    let base = tiny_tensors()?;
    let mut t = base.clone();
    t.remove("encoder.block.2.layer.1.DenseReluDense.wi_1.weight");
    let e = strict_error(&t);
    assert!(
        e.contains("missing: encoder.block.2.layer.1.DenseReluDense.wi_1.weight [64, 32]"),
        "{e}"
    );
    // umT5-style per-block tables in a T5 checkpoint are unexpected.
    let mut t = base.clone();
    t.insert(
        "encoder.block.1.layer.0.SelfAttention.relative_attention_bias.weight".into(),
        Tensor::zeros((32, 4), DType::F32, &Device::Cpu)?,
    );
    let e = strict_error(&t);
    assert!(
        e.contains("unexpected: encoder.block.1.layer.0.SelfAttention.relative_attention_bias"),
        "{e}"
    );
    let mut t = base.clone();
    t.insert(
        "encoder.block.0.layer.0.SelfAttention.o.weight".into(),
        Tensor::zeros((32, 31), DType::F32, &Device::Cpu)?,
    );
    let e = strict_error(&t);
    assert!(
        e.contains(
            "mis-shaped: encoder.block.0.layer.0.SelfAttention.o.weight: file [32, 31], expected [32, 32]"
        ),
        "{e}"
    );
    let mut t = base.clone();
    t.insert(
        "encoder.block.0.layer.0.SelfAttention.q.bias".into(),
        Tensor::zeros(32, DType::F32, &Device::Cpu)?,
    );
    let e = strict_error(&t);
    assert!(
        e.contains("unexpected: encoder.block.0.layer.0.SelfAttention.q.bias [32]"),
        "{e}"
    );
    Ok(())
}

#[test]
fn decoder_of_a_full_t5_checkpoint_is_ignored() -> Result<()> {
    let mut t = tiny_tensors()?;
    t.insert(
        "decoder.block.0.layer.0.SelfAttention.q.weight".into(),
        Tensor::zeros((32, 32), DType::F32, &Device::Cpu)?,
    );
    t.insert(
        "lm_head.weight".into(),
        Tensor::zeros((106, 32), DType::F32, &Device::Cpu)?,
    );
    let dir = tempfile::tempdir()?;
    std::fs::copy(tiny().join("config.json"), dir.path().join("config.json"))?;
    candle_core::safetensors::save(&t, dir.path().join("model.safetensors"))?;
    let w = Umt5Weights::open(dir.path())?;
    let mut ignored = w.ignored().to_vec();
    ignored.sort();
    assert_eq!(
        ignored,
        vec![
            "decoder.block.0.layer.0.SelfAttention.q.weight".to_string(),
            "lm_head.weight".to_string()
        ]
    );
    Ok(())
}

#[test]
fn umt5_weights_are_refused_and_missing_tokenizer_json_says_how_to_make_it() -> Result<()> {
    let umt5 = common::fixture("umt5", "model.safetensors");
    let e = GeActTextEncoder::open(&umt5, None, GEACT_MAX_LEN, DType::F32, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("umT5 weights"), "{e}");
    // LTX-Video's tokenizer/: spiece.model, no tokenizer.json.
    let root = tempfile::tempdir()?;
    let tk = root.path().join("tokenizer");
    std::fs::create_dir_all(&tk)?;
    std::fs::write(tk.join("spiece.model"), b"not read")?;
    let e = Umt5Tokenizer::open_t5(root.path(), GEACT_MAX_LEN)
        .unwrap_err()
        .to_string();
    assert!(e.contains("spiece.model but no tokenizer.json"), "{e}");
    assert!(e.contains("T5TokenizerFast"), "{e}");
    assert!(e.contains(&tk.display().to_string()), "{e}");
    Ok(())
}

#[test]
fn geact_cache_round_trips_and_checks_its_format() -> Result<()> {
    let m = meta()?;
    let enc = GeActTextEncoder::open(&tiny(), None, GEACT_MAX_LEN, DType::BF16, &Device::Cpu)?;
    let p = prompts(&m, "single");
    let out = enc.encode(&p)?;
    let emb = TextEmbedding {
        context: out.states.squeeze(0)?,
        mask: out.tokens.mask.iter().map(|v| *v != 0).collect(),
    };
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("a.safetensors");
    write_geact_cache(&path, &emb, &p[0])?;
    let back = read_geact_cache(&path, &Device::Cpu)?;
    assert_eq!(back.mask, emb.mask);
    assert_eq!(max_abs(&back.context, &emb.context), 0.0);
    // A FastWAM twin is not a GE-Act file.
    let other = dir.path().join("b.safetensors");
    write_cache_safetensors(&other, &emb, &p[0])?;
    let e = read_geact_cache(&other, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("fastwam-text-embedding"), "{e}");
    Ok(())
}
