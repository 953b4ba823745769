//! The umT5 reference fixture (layout of `shared/fixtures/umt5/`, see its README): the tiny
//! config's weights in f32 (`model.safetensors`) and bf16 (`model_bf16.safetensors`), the
//! reference outputs (`cases.safetensors`), the prompts with their tokenisation
//! (`prompts.json`), the tokenizer (`tokenizer/`) and cache files written by the reference
//! (`cache/`). Used by `robust-wam parity` (see `docs/parity.md`).
//!
//! Every case runs our tokenizer and encoder ([`super`]) and compares against the reference:
//! token ids and masks exactly, f32 outputs within an absolute tolerance (1e-4 in the README),
//! the bf16 model run in bf16 against the reference's bf16 outputs within their own (≈ 0.1).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, IndexOp, Tensor};

use super::{
    cache_file_name, read_cache_pt, relative_position_bucket, zero_padded_rows, TextError,
    Umt5Encoder, Umt5Tokenizer, Umt5Weights, CONTEXT_LEN, FASTWAM_ENC_ID,
};
use crate::wam::fastwam::fixture::{compare, Comparison};

/// The cases of the fixture README, in its order, plus the bucket table and the cache files.
pub const UMT5_CASES: [&str; 6] = ["pad128", "short", "long", "prompts", "buckets", "cache"];

/// Files whose presence marks a directory as a umT5 fixture.
const MARKERS: [&str; 4] = [
    "cases.safetensors",
    "model.safetensors",
    "prompts.json",
    "tokenizer",
];

/// Which tolerance a comparison is held to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Check {
    /// Our f32 encoder against the reference's f32 outputs.
    F32,
    /// Our bf16 encoder (bf16 weights, bf16 compute) against the reference's bf16 outputs.
    Bf16,
    /// Integers (token ids, masks, buckets) and the cache files: equal.
    Exact,
}

impl Check {
    /// Short label for tables.
    pub fn label(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::Exact => "exact",
        }
    }
}

/// Absolute tolerances: a comparison passes when `max |ours − ref| ≤ tol` (the fixture README's
/// atol), and `Exact` ones when they are equal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Umt5Tolerances {
    /// For [`Check::F32`] (README: 1e-4).
    pub f32: f64,
    /// For [`Check::Bf16`] (README: about 0.1, 2 % of max |x|).
    pub bf16: f64,
}

impl Default for Umt5Tolerances {
    fn default() -> Self {
        Self {
            f32: 1e-4,
            bf16: 0.1,
        }
    }
}

/// One compared output and the tolerance it was held to (`cmp.pass` is set by that tolerance).
#[derive(Debug, Clone)]
pub struct Umt5Comparison {
    /// f32, bf16 or exact.
    pub check: Check,
    /// Name (the reference tensor's), errors, pass.
    pub cmp: Comparison,
}

/// One prompt of `prompts.json` (the fields we check).
#[derive(Debug, Clone, serde::Deserialize)]
struct PromptRecord {
    prompt: String,
    n_tokens_before_truncation: usize,
    cache_file: String,
}

/// Whether `dir` looks like a umT5 fixture (`cases.safetensors`, `model.safetensors`,
/// `prompts.json` and `tokenizer/` present).
pub fn is_umt5_fixture(dir: &Path) -> bool {
    MARKERS.iter().all(|m| dir.join(m).exists())
}

/// An opened umT5 fixture: reference tensors, our encoders and tokenizer.
pub struct Umt5Fixture {
    dir: PathBuf,
    tensors: HashMap<String, Tensor>,
    prompts: Vec<PromptRecord>,
    tokenizer: Umt5Tokenizer,
    f32: Umt5Encoder,
    bf16: Option<Umt5Encoder>,
    /// Where the encoders run (the reference tensors stay on the CPU).
    device: Device,
}

impl Umt5Fixture {
    /// Open the fixture in `dir` (CPU). `model_bf16.safetensors` is optional; without it the
    /// bf16 comparisons are skipped.
    pub fn open(dir: &Path) -> Result<Self, TextError> {
        Self::open_on(dir, &Device::Cpu)
    }

    /// [`Self::open`] with the f32 and bf16 encoders on `device`.
    pub fn open_on(dir: &Path, device: &Device) -> Result<Self, TextError> {
        for m in MARKERS {
            if !dir.join(m).exists() {
                return Err(TextError::NotFound {
                    what: format!("umT5 fixture file {m}"),
                    path: dir.join(m),
                    hint: "a umT5 fixture holds cases.safetensors, model.safetensors, \
                           prompts.json and tokenizer/ (see shared/fixtures/umt5/README.md)"
                        .into(),
                });
            }
        }
        let cases = dir.join("cases.safetensors");
        let tensors = candle_core::safetensors::load(&cases, &Device::Cpu)
            .map_err(|e| TextError::Input(format!("umT5 fixture {}: {e}", cases.display())))?;
        let prompts_path = dir.join("prompts.json");
        let text = std::fs::read_to_string(&prompts_path).map_err(|e| {
            TextError::Input(format!("umT5 fixture {}: {e}", prompts_path.display()))
        })?;
        let prompts: Vec<PromptRecord> = serde_json::from_str(&text).map_err(|e| {
            TextError::Input(format!(
                "umT5 fixture {}: expected a list of {{prompt, n_tokens_before_truncation, \
                 cache_file, ...}}: {e}",
                prompts_path.display()
            ))
        })?;
        let f32 = Umt5Weights::open(&dir.join("model.safetensors"))?.load(DType::F32, device)?;
        let bf16_path = dir.join("model_bf16.safetensors");
        let bf16 = if bf16_path.is_file() {
            Some(Umt5Weights::open(&bf16_path)?.load(DType::BF16, device)?)
        } else {
            None
        };
        let tokenizer = Umt5Tokenizer::open(&dir.join("tokenizer"), CONTEXT_LEN)?;
        tokenizer.check_embedding_rows(f32.config().vocab)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            tensors,
            prompts,
            tokenizer,
            f32,
            bf16,
            device: device.clone(),
        })
    }

    fn get(&self, name: &str) -> Result<&Tensor, TextError> {
        self.tensors.get(name).ok_or_else(|| {
            TextError::Input(format!(
                "umT5 fixture {}: cases.safetensors has no tensor `{name}`",
                self.dir.display()
            ))
        })
    }

    /// Run one case of [`UMT5_CASES`].
    pub fn run_case(
        &self,
        case: &str,
        tol: Umt5Tolerances,
    ) -> Result<Vec<Umt5Comparison>, TextError> {
        let mut out = Runner {
            fx: self,
            tol,
            out: vec![],
        };
        match case {
            "pad128" | "short" | "long" | "prompts" => out.encoder_case(case)?,
            "buckets" => out.buckets()?,
            "cache" => out.cache()?,
            other => {
                return Err(TextError::Input(format!(
                    "unknown umT5 parity case `{other}`; known: {}, all",
                    UMT5_CASES.join(", ")
                )))
            }
        }
        Ok(out.out)
    }
}

struct Runner<'a> {
    fx: &'a Umt5Fixture,
    tol: Umt5Tolerances,
    out: Vec<Umt5Comparison>,
}

impl Runner<'_> {
    /// Compare `ours` with the reference tensor `name` (or `reference` when given).
    fn push(
        &mut self,
        check: Check,
        name: &str,
        ours: &Tensor,
        reference: Option<&Tensor>,
    ) -> Result<(), TextError> {
        let reference = match reference {
            Some(r) => r,
            None => self.fx.get(name)?,
        };
        let tol = match check {
            Check::F32 => self.tol.f32,
            Check::Bf16 => self.tol.bf16,
            Check::Exact => 0.0,
        };
        let mut cmp = compare(name, ours, reference, tol)
            .map_err(|e| TextError::Input(format!("umT5 parity: {e}")))?;
        cmp.pass = cmp.max_abs <= tol; // absolute, as the README states (NaN is +inf here)
        self.out.push(Umt5Comparison { check, cmp });
        Ok(())
    }

    /// Tokenize (the `prompts` case) or take the fixture's ids, run the f32 and bf16 encoders,
    /// compare the hidden states and the post-processed context.
    fn encoder_case(&mut self, case: &str) -> Result<(), TextError> {
        let (ids, mask) = if case == "prompts" {
            self.tokenize()?
        } else {
            let ids = self.fx.get(&format!("{case}.input_ids"))?.clone();
            let mask = self
                .fx
                .tensors
                .get(&format!("{case}.attention_mask"))
                .cloned();
            (ids, mask)
        };
        let dev = &self.fx.device;
        let ids = ids.to_device(dev)?;
        let mask = mask.map(|m| m.to_device(dev)).transpose()?;
        let (hidden, states) = self.fx.f32.forward_hidden_states(&ids, mask.as_ref())?; // [b, l, d]
        self.push(
            Check::F32,
            &format!("{case}.last_hidden_state"),
            &hidden,
            None,
        )?;
        if let Some(mask) = &mask {
            let ctx = zero_padded_rows(&hidden, mask)?; // [b, l, d]
            self.push(Check::F32, &format!("{case}.context"), &ctx, None)?;
        }
        for (k, h) in states.iter().enumerate() {
            let name = format!("{case}.hidden_states.{k}");
            if self.fx.tensors.contains_key(&name) {
                self.push(Check::F32, &name, h, None)?;
            }
        }
        let l = ids.dim(1)?;
        for i in 0..self.fx.f32.config().num_layers {
            let name = format!("{case}.position_bias.{i}");
            if self.fx.tensors.contains_key(&name) {
                let bias = self.fx.f32.position_bias(i, l)?; // [1, h, l, l]
                self.push(Check::F32, &name, &bias, None)?;
            }
        }
        if let Some(bf16) = &self.fx.bf16 {
            let hidden = bf16.forward(&ids, mask.as_ref())?; // [b, l, d] bf16
            self.push(
                Check::Bf16,
                &format!("{case}.bf16.last_hidden_state"),
                &hidden,
                None,
            )?;
            if let Some(mask) = &mask {
                let ctx = zero_padded_rows(&hidden, mask)?;
                self.push(Check::Bf16, &format!("{case}.bf16.context"), &ctx, None)?;
            }
        }
        Ok(())
    }

    /// Our tokenizer on `prompts.json`'s raw prompts: ids, mask and token counts compared
    /// exactly. Returns our ids and mask for the encoder.
    fn tokenize(&mut self) -> Result<(Tensor, Option<Tensor>), TextError> {
        let prompts: Vec<String> = self.fx.prompts.iter().map(|p| p.prompt.clone()).collect();
        let batch = self.fx.tokenizer.encode(&prompts)?;
        let (ids, mask) = batch.to_tensors(&Device::Cpu)?; // [b, L] u32
        self.push(Check::Exact, "prompts.input_ids", &ids, None)?;
        self.push(Check::Exact, "prompts.attention_mask", &mask, None)?;
        let n = |v: Vec<usize>| {
            Tensor::new(
                v.iter().map(|&x| x as u32).collect::<Vec<_>>(),
                &Device::Cpu,
            )
        };
        let want = n(self
            .fx
            .prompts
            .iter()
            .map(|p| p.n_tokens_before_truncation)
            .collect())?;
        self.push(
            Check::Exact,
            "prompts.json n_tokens_before_truncation",
            &n(batch.n_before_truncation.clone())?,
            Some(&want),
        )?;
        Ok((ids, Some(mask)))
    }

    /// `relative_position_bucket` for every `r` of `buckets.rel_pos`.
    fn buckets(&mut self) -> Result<(), TextError> {
        let cfg = self.fx.f32.config();
        let rel = self.fx.get("buckets.rel_pos")?.to_vec1::<i64>()?;
        let ours: Vec<i64> = rel
            .iter()
            .map(|r| relative_position_bucket(*r, cfg.num_buckets, cfg.max_dist) as i64)
            .collect();
        let ours = Tensor::new(ours, &Device::Cpu)?;
        self.push(Check::Exact, "buckets.bucket", &ours, None)
    }

    /// The reference's cache files, found under the name we compute for each prompt: their
    /// context equals `prompts.bf16.last_hidden_state[i]`, their mask `prompts.attention_mask[i]`.
    fn cache(&mut self) -> Result<(), TextError> {
        let want_ctx = self.fx.get("prompts.bf16.last_hidden_state")?.clone(); // [b, L, d]
        let want_mask = self.fx.get("prompts.attention_mask")?.clone(); // [b, L]
        let (_, l, _) = want_ctx.dims3()?;
        for (i, p) in self.fx.prompts.iter().enumerate() {
            let name = cache_file_name(&p.prompt, l, FASTWAM_ENC_ID);
            if name != p.cache_file {
                return Err(TextError::Input(format!(
                    "umT5 parity: prompt {i} gives cache name {name}, prompts.json says {}",
                    p.cache_file
                )));
            }
            let emb = read_cache_pt(&self.fx.dir.join("cache").join(&name), &Device::Cpu)?;
            let short = &name[..12];
            self.push(
                Check::Exact,
                &format!("cache/{short}….pt context"),
                &emb.context,
                Some(&want_ctx.i(i)?),
            )?;
            let mask: Vec<u8> = emb.mask.iter().map(|&m| u8::from(m)).collect();
            let mask = Tensor::new(mask, &Device::Cpu)?;
            self.push(
                Check::Exact,
                &format!("cache/{short}….pt mask"),
                &mask,
                Some(&want_mask.i(i)?),
            )?;
        }
        Ok(())
    }
}
