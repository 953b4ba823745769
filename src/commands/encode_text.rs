//! `robust-wam encode-text`: embed task strings with FastWAM's umT5 text encoder and write the
//! reference's text-embedding cache (`scripts/precompute_text_embeds.py`'s files, readable by
//! FastWAM's `RobotVideoDataset`) plus a safetensors twin.
//!
//! Per prompt: FastWAM's template, the tokenizer wrapper (cleaning, `</s>`, truncation/padding to
//! 128), the encoder, and `{sha256(prompt)}.t5_len128.wan22ti2v5b.pt` holding the raw bf16
//! output and the mask. Prompts are deduplicated in order, files already present are skipped
//! (resume) unless `--overwrite`, every file is written atomically.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, IndexOp};

use crate::hub::resolve_model_files;
use crate::text::tokenizer::TOKENIZER_PLACES;
use crate::text::weights::WAN_FILE_NAMES;
use crate::text::{
    cache_paths, fastwam_prompt, write_cache_pt, write_cache_safetensors, FastWamTextEncoder,
    TextEmbedding, CONTEXT_LEN, FASTWAM_ENC_ID,
};
use crate::util::{parse_device, Progress, ProgressMode};

/// How progress is shown (`--progress auto|bar|lines|none`): the crate's [`ProgressMode`].
pub use crate::util::ProgressMode as ProgressStyle;

/// Encoder compute precision.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TextDtype {
    /// bfloat16 throughout, as FastWAM runs the encoder (the default).
    Bf16,
    /// float32 (more exact than the reference; the cache is still stored as bf16).
    F32,
}

/// Which cache files to write per prompt.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum CacheFormat {
    /// The reference's `.pt` and the safetensors twin.
    Both,
    /// Only the reference's `.pt`.
    Pt,
    /// Only the safetensors twin.
    Safetensors,
}

/// Arguments of `robust-wam encode-text`.
#[derive(Debug, clap::Args)]
pub struct EncodeTextArgs {
    /// LeRobot dataset whose task strings to embed (meta/tasks.jsonl for v2.1,
    /// meta/tasks.parquet for v3.0): its root, or a Hugging Face dataset id
    /// `org/name[@revision]`; repeatable.
    #[arg(long, required_unless_present = "prompt")]
    pub dataset: Vec<PathBuf>,
    /// A task instruction to embed (stripped, then put into FastWAM's template, like the
    /// reference's `override_instruction`); repeatable.
    #[arg(long)]
    pub prompt: Vec<String>,
    /// The umT5 encoder: a Wan/FastWAM model folder (models_t5_umt5-xxl-enc-bf16.safetensors or
    /// .pth), a transformers UMT5EncoderModel folder, the weights file itself, or a Hugging Face
    /// repo id `org/name[@revision]` with either layout (HF_HUB_OFFLINE / HF_TOKEN / HF_HOME
    /// apply, as for the teacher).
    #[arg(long)]
    pub text_encoder: String,
    /// tokenizer.json, or a folder holding it (default: looked for under --text-encoder as
    /// tokenizer.json, google/umt5-xxl/tokenizer.json or tokenizer/tokenizer.json).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Cache directory (created); files already there are skipped unless --overwrite.
    #[arg(long, visible_alias = "output-dir")]
    pub out: PathBuf,
    /// Compute dtype.
    #[arg(long, value_enum, default_value_t = TextDtype::Bf16)]
    pub dtype: TextDtype,
    /// Device: cpu, cuda or cuda:N (cuda needs a build with --features cuda).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Prompts per encoder forward (the reference uses 16).
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Tokens per prompt (FastWAM: 128); part of the file name.
    #[arg(long, default_value_t = CONTEXT_LEN)]
    pub context_len: usize,
    /// Encoder id in the file name (FastWAM's dataset expects wan22ti2v5b).
    #[arg(long, default_value = FASTWAM_ENC_ID)]
    pub enc_id: String,
    /// Files to write per prompt.
    #[arg(long, value_enum, default_value_t = CacheFormat::Both)]
    pub format: CacheFormat,
    /// Re-encode prompts whose files exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EncodeTextSummary {
    /// Unique prompts considered.
    pub prompts: usize,
    /// Prompts encoded and written for the first time.
    pub new: usize,
    /// Prompts re-encoded over existing files (`--overwrite`).
    pub overwritten: usize,
    /// Prompts skipped because their files exist.
    pub skipped: usize,
    /// Prompts cut to `context_len` tokens (templated prompt, tokens before truncation).
    pub truncated: Vec<(String, usize)>,
}

/// The task strings of a LeRobot dataset (v2.1 or v3.0), by task index.
fn dataset_tasks(root: &Path) -> Result<Vec<String>> {
    let (ds, _) = crate::commands::open_dataset("--dataset", root, None)?;
    if ds.tasks().is_empty() {
        bail!(
            "{}: no task strings (meta/tasks.jsonl for LeRobot v2.1, meta/tasks.parquet for \
             v3.0); encode-text needs the dataset's instructions",
            root.display()
        );
    }
    Ok(ds.tasks().to_vec())
}

/// The first of `names` that `repo` has (hub cache or download), if any.
fn first_hub_file(repo: &str, names: &[&str]) -> Result<Option<PathBuf>> {
    for name in names {
        let files = resolve_model_files(repo, &[], &[name])
            .with_context(|| format!("--text-encoder {repo:?}"))?;
        if let Some(p) = files.get(name) {
            return Ok(Some(p.to_path_buf()));
        }
    }
    Ok(None)
}

/// Said when a repo id's files were looked for in the hub cache only.
fn offline_note() -> String {
    let opts = crate::hub::HubOptions::from_env();
    if opts.offline {
        format!(
            " in the hub cache {} (HF_HUB_OFFLINE is set: unset it to download, or pass a local \
             folder)",
            opts.cache_dir.display()
        )
    } else {
        String::new()
    }
}

/// Where the encoder lives and, for a repo id when `need_tokenizer`, its `tokenizer.json`.
///
/// A local file or folder is used as given. Otherwise `spec` is a Hugging Face repo id resolved
/// through [`crate::hub`] (cache or download): Wan's `models_t5_umt5-xxl-enc-bf16.{safetensors,
/// pth}`, else a transformers `model.safetensors` (or its index and shards) with `config.json`;
/// the snapshot folder holding them is returned, so the weights are read as from a local folder.
pub fn resolve_encoder(spec: &str, need_tokenizer: bool) -> Result<(PathBuf, Option<PathBuf>)> {
    let p = PathBuf::from(spec);
    if p.exists() {
        return Ok((p, None));
    }
    if !crate::hub::looks_like_repo_id(spec) {
        bail!("--text-encoder {spec:?}: no such file or folder, and not a Hugging Face repo id (org/name)")
    }
    let weights = match first_hub_file(spec, &WAN_FILE_NAMES)? {
        Some(w) => w,
        None => {
            let index = "model.safetensors.index.json";
            let w = first_hub_file(spec, &["model.safetensors", index])?.with_context(|| {
                format!(
                    "--text-encoder {spec:?}: the repo has none of {}, model.safetensors or \
                     {index}{}",
                    WAN_FILE_NAMES.join(", "),
                    offline_note()
                )
            })?;
            if w.file_name().is_some_and(|n| n == index) {
                let text = std::fs::read_to_string(&w)
                    .with_context(|| format!("reading {}", w.display()))?;
                let v: serde_json::Value = serde_json::from_str(&text)
                    .with_context(|| format!("{}: not JSON", w.display()))?;
                let mut shards: Vec<&str> = v
                    .get("weight_map")
                    .and_then(|m| m.as_object())
                    .with_context(|| format!("{}: no \"weight_map\"", w.display()))?
                    .values()
                    .filter_map(|s| s.as_str())
                    .collect();
                shards.sort();
                shards.dedup();
                resolve_model_files(spec, &shards, &[])
                    .with_context(|| format!("--text-encoder {spec:?}"))?;
            }
            first_hub_file(spec, &["config.json"])?;
            w
        }
    };
    let tokenizer = if need_tokenizer {
        Some(first_hub_file(spec, &TOKENIZER_PLACES)?.with_context(|| {
            format!(
                "--text-encoder {spec:?}: the repo has no tokenizer.json ({}){}; pass --tokenizer",
                TOKENIZER_PLACES.join(", "),
                offline_note()
            )
        })?)
    } else {
        None
    };
    let dir = weights
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| weights.clone());
    Ok((dir, tokenizer))
}

/// Run `encode-text`.
pub fn run(args: EncodeTextArgs) -> Result<EncodeTextSummary> {
    if args.batch_size == 0 {
        bail!("--batch-size must be at least 1");
    }
    // 1. Prompts, deduplicated in order (templated, uncleaned: the cache key).
    let mut prompts: Vec<String> = Vec::new();
    let mut rows = 0usize;
    for ds in &args.dataset {
        let tasks = dataset_tasks(ds)?;
        for (i, task) in tasks.iter().enumerate() {
            rows += 1;
            let p = fastwam_prompt(task)
                .with_context(|| format!("{}: task_index {i}", ds.display()))?;
            if !prompts.contains(&p) {
                prompts.push(p);
            }
        }
    }
    for task in &args.prompt {
        rows += 1;
        let p = fastwam_prompt(task.trim()).context("--prompt")?;
        if !prompts.contains(&p) {
            prompts.push(p);
        }
    }
    eprintln!(
        "Loaded {rows} task strings from {} dataset(s) and {} --prompt, deduplicated to {} prompts.",
        args.dataset.len(),
        args.prompt.len(),
        prompts.len()
    );

    // 2. What is already done.
    let wanted = |pt: &Path, st: &Path| match args.format {
        CacheFormat::Both => pt.is_file() && st.is_file(),
        CacheFormat::Pt => pt.is_file(),
        CacheFormat::Safetensors => st.is_file(),
    };
    let mut todo = Vec::new();
    let mut skipped = 0;
    for p in &prompts {
        let (pt, st) = cache_paths(&args.out, p, args.context_len, &args.enc_id);
        if wanted(&pt, &st) && !args.overwrite {
            skipped += 1;
        } else {
            todo.push(p.clone());
        }
    }
    eprintln!(
        "{}: {skipped} prompts already cached, {} to encode.",
        args.out.display(),
        todo.len()
    );
    let mut summary = EncodeTextSummary {
        prompts: prompts.len(),
        new: 0,
        overwritten: 0,
        skipped,
        truncated: Vec::new(),
    };
    if todo.is_empty() {
        report(&args, &summary, 0, 0.0);
        return Ok(summary);
    }

    // 3. Encoder and tokenizer (checked against each other before any work).
    let device = parse_device(&args.device)?;
    let (enc_path, hub_tokenizer) = resolve_encoder(&args.text_encoder, args.tokenizer.is_none())?;
    let dtype = match args.dtype {
        TextDtype::Bf16 => DType::BF16,
        TextDtype::F32 => DType::F32,
    };
    let t0 = Instant::now();
    let text = FastWamTextEncoder::open(
        &enc_path,
        args.tokenizer.as_deref().or(hub_tokenizer.as_deref()),
        args.context_len,
        dtype,
        &device,
    )?;
    let cfg = text.encoder().config();
    eprintln!(
        "Encoder {} ({} layers, d_model {}, {:.1} M params) in {:?} on {:?}, loaded in {:.1}s; \
         tokenizer {} ({} tokens).",
        enc_path.display(),
        cfg.num_layers,
        cfg.dim,
        cfg.num_params() as f64 / 1e6,
        dtype,
        device,
        t0.elapsed().as_secs_f64(),
        text.tokenizer().path().display(),
        text.tokenizer().vocab_size()
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;

    // 4. Encode in batches and write.
    let mut progress = Progress::new(
        "Encoding prompts",
        "prompts",
        todo.len() as u64,
        0,
        args.progress,
    );
    let start = Instant::now();
    for batch in todo.chunks(args.batch_size) {
        let (hidden, tokens) = text.encode_prompts_raw(batch)?; // [b, L, d], raw (not zeroed)
        for (i, prompt) in batch.iter().enumerate() {
            if tokens.truncated(i) {
                let msg = format!(
                    "truncated to {} tokens (had {}): {prompt:?}",
                    args.context_len, tokens.n_before_truncation[i]
                );
                progress.println(&msg);
                summary
                    .truncated
                    .push((prompt.clone(), tokens.n_before_truncation[i]));
            }
            let emb = TextEmbedding {
                context: hidden
                    .i(i)?
                    .to_dtype(DType::BF16)?
                    .to_device(&Device::Cpu)?,
                mask: tokens.mask[i * args.context_len..(i + 1) * args.context_len]
                    .iter()
                    .map(|m| *m != 0)
                    .collect(),
            };
            let (pt, st) = cache_paths(&args.out, prompt, args.context_len, &args.enc_id);
            let existed = wanted(&pt, &st);
            if args.format != CacheFormat::Safetensors {
                write_cache_pt(&pt, &emb)?;
            }
            if args.format != CacheFormat::Pt {
                write_cache_safetensors(&st, &emb, prompt)?;
            }
            if existed {
                summary.overwritten += 1;
            } else {
                summary.new += 1;
            }
        }
        progress.inc(batch.len() as u64);
    }
    progress.finish();
    report(&args, &summary, todo.len(), start.elapsed().as_secs_f64());
    Ok(summary)
}

/// The closing lines, as the reference logs them.
fn report(args: &EncodeTextArgs, summary: &EncodeTextSummary, encoded: usize, secs: f64) {
    eprintln!(
        "Over-length prompts (truncated to {} tokens): {}/{encoded}",
        args.context_len,
        summary.truncated.len(),
    );
    let rate = if secs > 0.0 {
        format!(", {:.2} prompts/s", encoded as f64 / secs)
    } else {
        String::new()
    };
    eprintln!(
        "Cache dir: {} | new={} overwrite={} skip={} ({secs:.1}s{rate})",
        args.out.display(),
        summary.new,
        summary.overwritten,
        summary.skipped,
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_local_paths_get_a_clear_error() {
        // Repo ids go through the hub (tests/umt5_encode_text.rs runs them on an offline cache).
        let e = resolve_encoder("./nope/x/y", true).unwrap_err().to_string();
        assert!(e.contains("no such file"), "{e}");
        let e = resolve_encoder("a/b/c", true).unwrap_err().to_string();
        assert!(e.contains("no such file"), "{e}");
    }
}
