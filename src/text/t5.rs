//! GE-Act's text conditions: the T5 v1.1-XXL encoder (`google/t5-v1_1-xxl`, shipped as
//! LTX-Video's `text_encoder/` + `tokenizer/`) run the way Genie-Envisioner runs it, and a
//! safetensors cache of its states.
//!
//! Paper: Raffel et al., "Exploring the Limits of Transfer Learning with a Unified Text-to-Text
//! Transformer" (T5; v1.1 = gated-GELU FFN, untied embeddings). The blocks are
//! [`Umt5Encoder`]'s with `shared_pos = true` ([`super::T5Config::xxl_v1_1`]).
//!
//! What GE-Act does (AgibotTech/Genie-Envisioner, `utils/data_utils.py::_encode_prompt`,
//! called by `runner/ge_trainer.py` every step and once for the empty caption):
//!
//! 1. `T5Tokenizer.from_pretrained(model, subfolder="tokenizer")(captions,
//!    padding="max_length", max_length=128, truncation=True, add_special_tokens=True)`: ids
//!    with `</s>` (1) appended, cut to 127 + `</s>`, right-padded with `<pad>` (0); mask 1 on the
//!    tokens and `</s>`. The caption is the LeRobot task string as is (no template, no
//!    cleaning); the unconditional caption is `""` (ids `[1, 0, 0, ...]`).
//! 2. `text_encoder(input_ids)[0]`: the encoder is called **without** `attention_mask`, so every
//!    position, padding included, attends to all 128 keys, and the padded rows' states are kept
//!    (not zeroed). The mask goes to the DiT only, as a `(1 − m)·(−10000)` key bias.
//! 3. In the trainer's weight dtype (bf16 under `mixed_precision: bf16`), recomputed on the fly:
//!    GE-Act has no text-embedding cache on disk. [`write_geact_cache`] is this crate's own
//!    cache (format [`GEACT_CACHE_FORMAT`]), so that the DiT side need not hold the 9.5 GB
//!    encoder.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::{
    EncoderFamily, TextEmbedding, TextError, TokenizedBatch, Umt5Encoder, Umt5Tokenizer,
    Umt5Weights,
};

/// GE-Act's `max_sequence_length` (tokenizer `max_length`, text length `Lt`).
pub const GEACT_MAX_LEN: usize = 128;

/// Encoder id in GE-Act cache names: [`super::enc_id_from_model_id`] of `Lightricks/LTX-Video`.
pub const GEACT_ENC_ID: &str = "ltxvideo";

/// The `format` metadata of a GE-Act text-embedding cache file.
pub const GEACT_CACHE_FORMAT: &str = "geact-t5-text-embedding";

/// GE-Act's text conditions for a batch of captions.
#[derive(Debug, Clone)]
pub struct GeActTextStates {
    /// `prompt_embeds`: the encoder output, padded rows kept, `[b, max_len, d_model]` in the
    /// compute dtype.
    pub states: Tensor,
    /// `prompt_attention_mask` as u32 (1 = token incl. `</s>`), `[b, max_len]`.
    pub mask: Tensor,
    /// The tokenization (ids, per-prompt counts, truncation).
    pub tokens: TokenizedBatch,
}

/// T5 v1.1 tokenizer and encoder, checked against each other, run as GE-Act runs them.
#[derive(Debug, Clone)]
pub struct GeActTextEncoder {
    tokenizer: Umt5Tokenizer,
    encoder: Umt5Encoder,
    weights_path: PathBuf,
}

impl GeActTextEncoder {
    /// Open the T5 encoder at `encoder` (LTX-Video's `text_encoder/` folder, a transformers
    /// `T5EncoderModel` folder or file, see [`Umt5Weights::open`]) and its `tokenizer.json` at
    /// `tokenizer` (default: looked for beside the weights, incl. `../tokenizer/`), in `dtype`
    /// (GE-Act: bf16) on `device`.
    ///
    /// The weights must be a T5 (shared bias table) encoder: a umT5 checkpoint is an error.
    pub fn open(
        encoder: &Path,
        tokenizer: Option<&Path>,
        max_len: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, TextError> {
        let weights = Umt5Weights::open(encoder)?;
        Self::from_weights(&weights, encoder, tokenizer, max_len, dtype, device)
    }

    /// Like [`GeActTextEncoder::open`] with weights already opened and checked.
    pub fn from_weights(
        weights: &Umt5Weights,
        encoder: &Path,
        tokenizer: Option<&Path>,
        max_len: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<Self, TextError> {
        if weights.config().family() != EncoderFamily::T5 {
            return Err(TextError::Config {
                origin: encoder.display().to_string(),
                msg: "these are umT5 weights (a bias table per block); GE-Act's text encoder is \
                      T5 v1.1 (one table, block 0's, shared): pass LTX-Video's text_encoder/"
                    .into(),
            });
        }
        let tok_path = super::pipeline::tokenizer_place(encoder, tokenizer);
        let tokenizer = Umt5Tokenizer::open_t5(&tok_path, max_len)?;
        tokenizer.check_embedding_rows(weights.config().vocab)?;
        Ok(Self {
            tokenizer,
            encoder: weights.load(dtype, device)?,
            weights_path: encoder.to_path_buf(),
        })
    }

    /// The encoder.
    pub fn encoder(&self) -> &Umt5Encoder {
        &self.encoder
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Umt5Tokenizer {
        &self.tokenizer
    }

    /// Where the weights came from.
    pub fn weights_path(&self) -> &Path {
        &self.weights_path
    }

    /// GE-Act's `get_text_conditions(tokenizer, text_encoder, captions)`: tokenize (no
    /// cleaning, `""` allowed), run the encoder with no attention mask, keep every row.
    ///
    /// # Shapes
    /// → states `[b, max_len, d_model]` (compute dtype), mask `[b, max_len]` u32.
    pub fn encode(&self, captions: &[String]) -> Result<GeActTextStates, TextError> {
        let tokens = self.tokenizer.encode(captions)?;
        let (ids, mask) = tokens.to_tensors(self.encoder.device())?;
        let states = self.encoder.forward(&ids, None)?;
        Ok(GeActTextStates {
            states,
            mask,
            tokens,
        })
    }
}

/// Write one caption's GE-Act text embedding: `context` (`[L, D]`, the dtype given; encode-text
/// writes bf16) and `mask` (BOOL `[L]`), metadata `format` = [`GEACT_CACHE_FORMAT`],
/// `prompt` (the caption), `n_valid`, and `encoder_attention_mask` = `none` (how the states were
/// computed). Atomic.
pub fn write_geact_cache(path: &Path, emb: &TextEmbedding, caption: &str) -> Result<(), TextError> {
    super::cache::write_safetensors_with_meta(
        path,
        emb,
        &[
            ("format", GEACT_CACHE_FORMAT),
            ("prompt", caption),
            ("n_valid", &emb.n_valid().to_string()),
            ("encoder_attention_mask", "none"),
        ],
    )
}

/// Read a file written by [`write_geact_cache`]; a file of another `format` (e.g. FastWAM's
/// umT5 twin) is an error naming it.
///
/// # Shapes
/// → context `[L, D]`, mask `L` entries.
pub fn read_geact_cache(path: &Path, device: &Device) -> Result<TextEmbedding, TextError> {
    let format = super::cache::safetensors_format(path)?;
    if format.as_deref() != Some(GEACT_CACHE_FORMAT) {
        return Err(TextError::Cache {
            path: path.to_path_buf(),
            msg: format!(
                "format metadata is {format:?}, expected {GEACT_CACHE_FORMAT:?} (write it with \
                 `robust-wam encode-text --text-encoder LTX-Video/text_encoder`)"
            ),
        });
    }
    super::read_cache_safetensors(path, device)
}
