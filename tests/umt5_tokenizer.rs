//! FastWAM's tokenizer wrapper against the fixture: cleaning, `</s>`, truncation to 127 +
//! `</s>`, right padding with 0, the mask, and the prompts case end to end through the encoder.

mod common;

use std::path::PathBuf;

use candle_core::{DType, Device};
use common::prompt_cases;
use robust_wam::text::{
    clean_whitespace, fastwam_prompt, zero_padded_rows, TextError, Umt5Tokenizer, Umt5Weights,
    CONTEXT_LEN,
};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixture(name: &str) -> PathBuf {
    common::fixture("umt5", name)
}

#[test]
fn ids_and_mask_equal_the_reference_for_every_prompt() -> Result<()> {
    let cases = prompt_cases()?;
    let ref_t = candle_core::safetensors::load(fixture("cases.safetensors"), &Device::Cpu)?;
    let want_ids = ref_t["prompts.input_ids"].to_vec2::<i64>()?;
    let want_mask = ref_t["prompts.attention_mask"].to_vec2::<i64>()?;
    let tok = Umt5Tokenizer::open(&fixture("tokenizer"), CONTEXT_LEN)?;
    assert_eq!(tok.vocab_size(), 191);
    let prompts: Vec<String> = cases.iter().map(|c| c.prompt.clone()).collect();
    let batch = tok.encode(&prompts)?;
    assert_eq!(batch.len(), 4);
    for (i, c) in cases.iter().enumerate() {
        assert_eq!(
            clean_whitespace(&c.prompt),
            c.cleaned,
            "cleaning of prompt {i}"
        );
        let ids: Vec<i64> = batch.ids[i * 128..(i + 1) * 128]
            .iter()
            .map(|v| *v as i64)
            .collect();
        let mask: Vec<i64> = batch.mask[i * 128..(i + 1) * 128]
            .iter()
            .map(|v| *v as i64)
            .collect();
        assert_eq!(ids, want_ids[i], "ids of prompt {i}");
        assert_eq!(mask, want_mask[i], "mask of prompt {i}");
        assert_eq!(batch.n_valid[i], c.n_valid);
        assert_eq!(batch.n_before_truncation[i], c.n_tokens_before_truncation);
        assert_eq!(batch.truncated(i), c.truncated);
        // `</s>` (id 1) is always the last real token, truncated or not.
        assert_eq!(ids[c.n_valid - 1], 1, "prompt {i} ends with </s>");
    }
    assert!(
        batch.truncated(2),
        "the 190-token prompt is cut to 127 + </s>"
    );
    Ok(())
}

#[test]
fn prompts_end_to_end_match_the_reference_context() -> Result<()> {
    let cases = prompt_cases()?;
    let tok = Umt5Tokenizer::open(&fixture("tokenizer/tokenizer.json"), CONTEXT_LEN)?;
    let enc = Umt5Weights::open(&fixture("model.safetensors"))?.load(DType::F32, &Device::Cpu)?;
    tok.check_embedding_rows(enc.config().vocab)?;
    let prompts: Vec<String> = cases.iter().map(|c| c.prompt.clone()).collect();
    let (ids, mask) = tok.encode(&prompts)?.to_tensors(&Device::Cpu)?;
    let ctx = zero_padded_rows(&enc.forward(&ids, Some(&mask))?, &mask)?;
    let ref_t = candle_core::safetensors::load(fixture("cases.safetensors"), &Device::Cpu)?;
    let diff = (ctx - &ref_t["prompts.context"])?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?;
    println!("prompts end to end: context max |Δ| = {diff:.3e}");
    assert!(diff <= 1e-4, "end-to-end context off by {diff}");
    Ok(())
}

#[test]
fn cleaning_matches_python_on_edge_cases() -> Result<()> {
    #[derive(serde::Deserialize)]
    struct Case {
        raw: String,
        cleaned: String,
    }
    #[derive(serde::Deserialize)]
    struct File {
        cases: Vec<Case>,
    }
    let f: File = serde_json::from_str(&std::fs::read_to_string(fixture("clean_cases.json"))?)?;
    assert!(f.cases.len() >= 10);
    for c in &f.cases {
        assert_eq!(clean_whitespace(&c.raw), c.cleaned, "raw {:?}", c.raw);
    }
    Ok(())
}

#[test]
fn empty_task_and_empty_prompt_are_clear_errors() -> Result<()> {
    let err = fastwam_prompt("  \t").unwrap_err().to_string();
    assert!(err.contains("task string \"  \\t\" is empty"), "{err}");
    assert_eq!(
        fastwam_prompt("turn on the stove")?,
        "A video recorded from a robot's point of view executing the following instruction: turn on the stove"
    );
    let tok = Umt5Tokenizer::open(&fixture("tokenizer"), CONTEXT_LEN)?;
    let err = tok
        .encode(&[" &#x20; ".to_string()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("empty after cleaning"), "{err}");
    Ok(())
}

#[test]
fn tokenizer_larger_than_the_embedding_is_an_error() -> Result<()> {
    let tok = Umt5Tokenizer::open(&fixture("tokenizer"), CONTEXT_LEN)?;
    tok.check_embedding_rows(512)?; // spare rows are fine (umT5 has them too)
    let err = tok.check_embedding_rows(100).unwrap_err();
    assert!(matches!(err, TextError::Tokenizer { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("191 tokens") && msg.contains("100 rows"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn missing_tokenizer_names_the_places_it_looked() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let msg = Umt5Tokenizer::open(dir.path(), CONTEXT_LEN)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("google/umt5-xxl/tokenizer.json"), "{msg}");
    Ok(())
}

#[test]
fn shorter_max_len_truncates_keeping_eos() -> Result<()> {
    let tok = Umt5Tokenizer::open(&fixture("tokenizer"), 8)?;
    let b = tok.encode(&[fastwam_prompt("turn on the stove")?])?;
    assert_eq!(b.ids.len(), 8);
    assert_eq!(b.ids[7], 1);
    assert!(b.truncated(0));
    assert_eq!(b.n_before_truncation[0], 18);
    let (ids, _) = b.to_tensors(&Device::Cpu)?;
    assert_eq!(ids.dims(), &[1, 8]);
    Ok(())
}

/// FastWAM's two paths to a context: `encode_prompt` on the fly, and the dataset's cache read.
#[test]
fn on_the_fly_and_cached_contexts_match_the_reference() -> Result<()> {
    use robust_wam::text::{load_cached_context, FastWamTextEncoder, FASTWAM_ENC_ID};
    let cases = prompt_cases()?;
    let prefix = robust_wam::text::FASTWAM_PROMPT_TEMPLATE.replace("{task}", "");
    let tasks: Vec<String> = cases
        .iter()
        .map(|c| c.prompt.strip_prefix(&prefix).unwrap().to_string())
        .collect();
    let ref_t = candle_core::safetensors::load(fixture("cases.safetensors"), &Device::Cpu)?;
    let max_abs = |a: &candle_core::Tensor, b: &candle_core::Tensor| -> Result<f32> {
        Ok((a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()?)
    };
    let text = FastWamTextEncoder::open(
        &fixture("model.safetensors"),
        Some(&fixture("tokenizer")),
        CONTEXT_LEN,
        DType::F32,
        &Device::Cpu,
    )?;
    let ctx = text.encode_tasks(&tasks)?;
    assert!(max_abs(&ctx, &ref_t["prompts.context"])? <= 1e-4);
    for (i, task) in tasks.iter().enumerate() {
        let cached =
            load_cached_context(&fixture("cache"), task, 128, FASTWAM_ENC_ID, &Device::Cpu)?;
        let want = ref_t["prompts.bf16.context"].get(i)?;
        assert_eq!(max_abs(&cached, &want)?, 0.0, "cached context {i}");
    }
    let err = load_cached_context(
        &fixture("cache"),
        "open the drawer",
        128,
        FASTWAM_ENC_ID,
        &Device::Cpu,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("robust-wam encode-text"), "{err}");
    Ok(())
}
