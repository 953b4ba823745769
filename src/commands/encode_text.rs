//! `robust-wam encode-text`: embed task strings with FastWAM's umT5 text encoder and write the
//! reference's text-embedding cache (`scripts/precompute_text_embeds.py`'s files, readable by
//! FastWAM's `RobotVideoDataset`) plus a safetensors twin.
//!
//! Per prompt: FastWAM's template, the tokenizer wrapper (cleaning, `</s>`, truncation/padding to
//! 128), the encoder, and `{sha256(prompt)}.t5_len128.wan22ti2v5b.pt` holding the raw bf16
//! output and the mask. Prompts are deduplicated in order, files already present are skipped
//! (resume) unless `--overwrite`, every file is written atomically.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, IndexOp};

use crate::text::{
    cache_paths, fastwam_prompt, write_cache_pt, write_cache_safetensors, FastWamTextEncoder,
    TextEmbedding, CONTEXT_LEN, FASTWAM_ENC_ID,
};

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

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressStyle {
    /// A bar on a terminal, plain lines otherwise.
    Auto,
    /// A bar.
    Bar,
    /// One plain line per batch.
    Lines,
    /// Nothing but the summary.
    None,
}

/// Arguments of `robust-wam encode-text`.
#[derive(Debug, clap::Args)]
pub struct EncodeTextArgs {
    /// LeRobot dataset root whose task strings to embed (meta/tasks.jsonl for v2.1,
    /// meta/tasks.parquet for v3.0); repeatable.
    #[arg(long, required_unless_present = "prompt")]
    pub dataset: Vec<PathBuf>,
    /// A task instruction to embed (stripped, then put into FastWAM's template, like the
    /// reference's `override_instruction`); repeatable.
    #[arg(long)]
    pub prompt: Vec<String>,
    /// The umT5 encoder: a Wan/FastWAM model folder (models_t5_umt5-xxl-enc-bf16.safetensors or
    /// .pth), a transformers UMT5EncoderModel folder, or the weights file itself.
    #[arg(long)]
    pub text_encoder: String,
    /// tokenizer.json, or a folder holding it (default: looked for under --text-encoder as
    /// tokenizer.json, google/umt5-xxl/tokenizer.json or tokenizer/tokenizer.json).
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    /// Cache directory (created); files already there are skipped unless --overwrite.
    #[arg(long)]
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
    #[arg(long, value_enum, default_value_t = ProgressStyle::Auto)]
    pub progress: ProgressStyle,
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

/// The task strings of a LeRobot dataset, by task index.
///
/// Kept small and local on purpose: swap for `crate::data::LeRobotDataset::tasks()` once the
/// dataset reader is on this branch.
fn dataset_tasks(root: &Path) -> Result<Vec<String>> {
    let meta = root.join("meta");
    let jsonl = meta.join("tasks.jsonl");
    let parquet = meta.join("tasks.parquet");
    let mut tasks: Vec<(i64, String)> = Vec::new();
    if jsonl.is_file() {
        let text = std::fs::read_to_string(&jsonl)
            .with_context(|| format!("reading {}", jsonl.display()))?;
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let v: serde_json::Value = serde_json::from_str(line)
                .with_context(|| format!("{}:{}: not JSON", jsonl.display(), n + 1))?;
            let task = v.get("task").and_then(|t| t.as_str()).with_context(|| {
                format!(
                    "{}:{}: missing string field \"task\"",
                    jsonl.display(),
                    n + 1
                )
            })?;
            let idx = v
                .get("task_index")
                .and_then(|t| t.as_i64())
                .unwrap_or(n as i64);
            tasks.push((idx, task.to_string()));
        }
    } else if parquet.is_file() {
        use parquet::file::reader::{FileReader, SerializedFileReader};
        use parquet::record::Field;
        let file = std::fs::File::open(&parquet)
            .with_context(|| format!("opening {}", parquet.display()))?;
        let reader = SerializedFileReader::new(file)
            .with_context(|| format!("{}: not a parquet file", parquet.display()))?;
        let rows = reader
            .get_row_iter(None)
            .with_context(|| format!("reading rows of {}", parquet.display()))?;
        for (n, row) in rows.enumerate() {
            let row = row.with_context(|| format!("{}: row {n}", parquet.display()))?;
            let mut task = None;
            let mut idx = n as i64;
            for (name, field) in row.get_column_iter() {
                match (name.as_str(), field) {
                    ("task", Field::Str(s)) => task = Some(s.clone()),
                    ("task_index", Field::Long(i)) => idx = *i,
                    ("task_index", Field::Int(i)) => idx = i64::from(*i),
                    _ => {}
                }
            }
            let task = task.with_context(|| {
                format!(
                    "{}: row {n} has no string column \"task\"",
                    parquet.display()
                )
            })?;
            tasks.push((idx, task));
        }
    } else {
        bail!(
            "{}: no meta/tasks.jsonl (LeRobot v2.1) or meta/tasks.parquet (v3.0); is this a \
             LeRobot dataset root?",
            root.display()
        );
    }
    tasks.sort_by_key(|t| t.0);
    Ok(tasks.into_iter().map(|t| t.1).collect())
}

/// Where the encoder lives: a local path, or an explanation of why a repo id cannot be used.
fn resolve_encoder(spec: &str) -> Result<PathBuf> {
    let p = PathBuf::from(spec);
    if p.exists() {
        return Ok(p);
    }
    let looks_like_repo = spec.split('/').count() == 2 && !spec.starts_with('.');
    if looks_like_repo {
        bail!(
            "--text-encoder {spec:?}: no such local path, and Hugging Face repo ids are not \
             resolved yet (the hub module is still being written). Download the encoder \
             first, e.g. `huggingface-cli download Wan-AI/Wan2.1-T2V-1.3B \
             models_t5_umt5-xxl-enc-bf16.pth 'google/umt5-xxl/*' --local-dir DIR`, and pass \
             --text-encoder DIR"
        );
    }
    bail!("--text-encoder {spec:?}: no such file or folder")
}

fn parse_device(name: &str) -> Result<Device> {
    let lower = name.trim().to_ascii_lowercase();
    match lower.as_str() {
        "cpu" => Ok(Device::Cpu),
        _ => {
            let ordinal = match lower.strip_prefix("cuda") {
                Some("") => 0,
                Some(rest) => rest
                    .strip_prefix(':')
                    .and_then(|n| n.parse().ok())
                    .with_context(|| format!("--device {name:?}: expected cpu, cuda or cuda:N"))?,
                None => bail!("--device {name:?}: expected cpu, cuda or cuda:N"),
            };
            Device::new_cuda(ordinal).with_context(|| {
                format!("--device {name}: CUDA needs a build with --features cuda and a GPU")
            })
        }
    }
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
    let enc_path = resolve_encoder(&args.text_encoder)?;
    let dtype = match args.dtype {
        TextDtype::Bf16 => DType::BF16,
        TextDtype::F32 => DType::F32,
    };
    let t0 = Instant::now();
    let text = FastWamTextEncoder::open(
        &enc_path,
        args.tokenizer.as_deref(),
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
    let style = match args.progress {
        ProgressStyle::Auto if std::io::stderr().is_terminal() => ProgressStyle::Bar,
        ProgressStyle::Auto => ProgressStyle::Lines,
        s => s,
    };
    let bar = (style == ProgressStyle::Bar).then(|| {
        let bar = indicatif::ProgressBar::new(todo.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "Encoding prompts [{elapsed_precise}] {wide_bar} {pos}/{len} ({per_sec}, ETA {eta})",
            )
            .expect("valid template"),
        );
        bar
    });
    let start = Instant::now();
    let mut done = 0usize;
    for batch in todo.chunks(args.batch_size) {
        let (hidden, tokens) = text.encode_prompts_raw(batch)?; // [b, L, d], raw (not zeroed)
        for (i, prompt) in batch.iter().enumerate() {
            if tokens.truncated(i) {
                let msg = format!(
                    "truncated to {} tokens (had {}): {prompt:?}",
                    args.context_len, tokens.n_before_truncation[i]
                );
                match &bar {
                    Some(b) => b.println(&msg),
                    None if style != ProgressStyle::None => eprintln!("{msg}"),
                    None => {}
                }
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
        done += batch.len();
        match &bar {
            Some(b) => b.inc(batch.len() as u64),
            None if style == ProgressStyle::Lines => {
                let secs = start.elapsed().as_secs_f64();
                eprintln!(
                    "Encoding prompts: {done}/{} ({:.2} prompts/s)",
                    todo.len(),
                    done as f64 / secs.max(1e-9)
                );
            }
            None => {}
        }
    }
    if let Some(b) = &bar {
        b.finish();
    }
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
    fn repo_ids_get_a_clear_error() {
        let e = resolve_encoder("Wan-AI/Wan2.1-T2V-1.3B")
            .unwrap_err()
            .to_string();
        assert!(e.contains("repo ids are not resolved yet"), "{e}");
        let e = resolve_encoder("./nope/x/y").unwrap_err().to_string();
        assert!(e.contains("no such file"), "{e}");
    }

    #[test]
    fn devices_parse() {
        assert!(parse_device("cpu").unwrap().is_cpu());
        assert!(parse_device("tpu").is_err());
        assert!(parse_device("cuda:x").is_err());
    }
}
