//! `robust-wam predict`: sample an action chunk with the WAM's own sampler from an exported
//! checkpoint (`--checkpoint EXPORT_DIR`) or a base model described by a finetune config
//! (`--config configs/X.yaml`: its `model.checkpoint`, VAE, cameras, text source, and statistics
//! computed from its dataset), for a dataset frame (`--episode E --frame T`) or for given images
//! + instruction + proprio (`--image CAM=FILE ... --state ... --prompt ...`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;

use super::PolicyLocation;
use crate::data::LeRobotDataset;
use crate::policy::{Policy, PolicyInput, PolicyOptions, PolicyOutput};
use crate::train::config::FinetuneConfig;
use crate::train::data::MinMax;
use crate::util::parse_device;

/// Where a policy comes from and how it samples: the flags `predict` and `serve` share.
#[derive(Debug, Args)]
pub struct PolicyArgs {
    /// The policy: a directory written by `robust-wam export`, a training checkpoint
    /// (`RUN/checkpoints/last` or `RUN/checkpoints/000100`, exported in memory), a run directory
    /// (its `checkpoints/last`), or a Hugging Face repo id of an uploaded export
    /// (`org/name[@revision]`). A local directory wins over a repo id.
    #[arg(long, conflicts_with = "config", required_unless_present = "config")]
    pub checkpoint: Option<String>,
    /// Instead of an export: a finetune config whose `model.checkpoint` (base WAM, or seeded
    /// random init when null), VAE, cameras and text source are used; the normalisation
    /// statistics are computed from its dataset.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the initial noise (FastWAM's closed loop uses 42 on every call; `serve` uses it
    /// for every request).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// How the policy is loaded and sampled.
    #[command(flatten)]
    pub load: PolicyLoadArgs,
}

/// How a policy is loaded and sampled: the flags `predict`, `serve` and `eval` share.
#[derive(Debug, Args)]
pub struct PolicyLoadArgs {
    /// Sampler steps (default: the model config's num_inference_steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// VAE weights overriding policy.json's: a file, or a Hugging Face id
    /// `org/name[@rev]` (its Wan2.2_VAE.pth) or `org/name[@rev]:file`.
    #[arg(long)]
    pub vae: Option<String>,
    /// Embed the prompt on the fly with this umT5 encoder instead of the run's text source: a
    /// folder with the weights and tokenizer.json, the weights file, or a Hugging Face repo id
    /// `org/name[@revision]` (as for `encode-text --text-encoder`); for instructions a umT5
    /// cache lacks (paraphrases).
    #[arg(long)]
    pub text_encoder: Option<String>,
    /// The tokenizer of --text-encoder (`tokenizer.json` or its folder; default: beside the
    /// weights).
    #[arg(long, requires = "text_encoder")]
    pub tokenizer: Option<PathBuf>,
    /// `cpu`, `cuda`, `cuda:N`, `metal`.
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

/// Where the policy comes from.
#[derive(Debug, Clone)]
pub enum PolicySource {
    /// An export, a training checkpoint, or a hub export (`--checkpoint`), with its label.
    Located(PolicyLocation, String),
    /// A finetune config's base model (`--config`).
    Config(PathBuf),
}

impl PolicySource {
    /// The label for logs and metadata (no host paths: a repo id, directory or file name).
    pub fn label(&self) -> String {
        match self {
            Self::Located(_, l) => l.clone(),
            Self::Config(p) => format!(
                "{} (base model)",
                p.file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
            ),
        }
    }
}

impl PolicyArgs {
    /// Where the policy comes from (a `--checkpoint` is located, hub ids resolved).
    pub fn source(&self) -> anyhow::Result<PolicySource> {
        match (&self.checkpoint, &self.config) {
            (Some(c), _) => {
                let (loc, label) = super::locate_policy(c)?;
                Ok(PolicySource::Located(loc, label))
            }
            (None, Some(cfg)) => Ok(PolicySource::Config(cfg.clone())),
            (None, None) => bail!(
                "pass --checkpoint (an export, RUN/checkpoints/last, a run directory or a repo \
                 id) or --config CONFIG.yaml"
            ),
        }
    }
}

impl PolicyLoadArgs {
    /// The loading overrides (`--vae` and `--text-encoder` hub ids are resolved here).
    pub fn options(&self) -> anyhow::Result<PolicyOptions> {
        let opts = crate::hub::HubOptions::from_env();
        let vae = self
            .vae
            .as_deref()
            .map(|v| {
                crate::hub::resolve_weights_file("--vae", v, crate::policy::VAE_FILE_NAMES, &opts)
            })
            .transpose()?;
        let (text_encoder, hub_tokenizer) = match &self.text_encoder {
            Some(t) => {
                let (p, tok) = super::encode_text::resolve_encoder(t, self.tokenizer.is_none())?;
                (Some(p), tok)
            }
            None => (None, None),
        };
        Ok(PolicyOptions {
            vae,
            text_encoder,
            text_tokenizer: self.tokenizer.clone().or(hub_tokenizer),
            steps: self.steps,
        })
    }
}

/// Load the policy `src` names (an export, a training checkpoint exported in memory, or a
/// finetune config's base model); errors name the flag and the path; the policy is labelled
/// with [`PolicySource::label`].
pub fn load_policy(
    src: &PolicySource,
    device: &candle_core::Device,
    opts: &PolicyOptions,
) -> anyhow::Result<Policy> {
    let mut p = match src {
        PolicySource::Config(path) => policy_from_config(path, device, opts)
            .with_context(|| format!("--config {}", path.display()))?,
        PolicySource::Located(PolicyLocation::Export(dir), l) => {
            Policy::load_with(dir, device, opts).with_context(|| format!("--checkpoint {l}"))?
        }
        PolicySource::Located(PolicyLocation::Training(ck), l) => {
            super::export::policy_from_checkpoint(ck, device, opts)
                .with_context(|| format!("--checkpoint {l} (a training checkpoint)"))?
        }
    };
    p.set_label(src.label());
    Ok(p)
}

/// Arguments of `robust-wam predict`.
#[derive(Debug, Args)]
pub struct PredictArgs {
    /// The policy and its sampling flags.
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// The LeRobot dataset to take the observation from: a dataset root or a Hugging Face
    /// dataset id `org/name[@revision]` (default: the one the policy was trained on, when it is
    /// a hub id or on this machine).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Revision (branch, tag or commit) of a --dataset hub id.
    #[arg(long, requires = "dataset")]
    pub revision: Option<String>,
    /// Episode index of the observation (dataset mode).
    #[arg(long, default_value_t = 0)]
    pub episode: usize,
    /// Frame index within the episode (dataset mode).
    #[arg(long, default_value_t = 0)]
    pub frame: usize,
    /// An image per camera, `CAMERA=FILE` (repeat for each camera); switches to given-input mode
    /// (with --state and --prompt).
    #[arg(long = "image", value_name = "CAMERA=FILE")]
    pub images: Vec<String>,
    /// The raw proprio row, comma-separated (given-input mode).
    #[arg(long, allow_hyphen_values = true)]
    pub state: Option<String>,
    /// The task instruction (given-input mode; in dataset mode it overrides the episode's task).
    #[arg(long)]
    pub prompt: Option<String>,
    /// Also write the result as JSON to this file.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Policy for a finetune config's base model: the config's checkpoint (or random init), its
/// VAE and text source, and the family's statistics (min/max or q01/q99) over its dataset.
pub fn policy_from_config(
    path: &Path,
    device: &candle_core::Device,
    opts: &PolicyOptions,
) -> anyhow::Result<Policy> {
    let cfg = FinetuneConfig::load(path, &[])?;
    cfg.validate()?;
    let (model, norm, text_dim) = super::finetune::base_policy_model(&cfg, device)?;
    let (ds, _) = super::open_dataset("data.dataset", &cfg.data.dataset, None)?;
    let stats = |key: &str| -> anyhow::Result<MinMax> {
        let (mut all, mut dim) = (vec![], 0);
        for ep in ds.episodes() {
            let (v, d) = ds.column_f32(ep.index, key)?;
            crate::train::data::check_finite(&ds, ep.index, key, &v, d)?;
            all.extend(v);
            dim = d;
        }
        Ok(MinMax::for_normalization(&all, dim, norm))
    };
    let vae = super::finetune::vae_of(&cfg)?;
    let (mut action_stats, mut state_stats) =
        (stats(&cfg.data.action_key)?, stats(&cfg.data.state_key)?);
    if let Some(p) = &cfg.data.stats {
        // the base checkpoint's own normalisation (the family's statistics file)
        (action_stats, state_stats) =
            super::finetune::read_stats_of(&cfg, p, action_stats.dim(), state_stats.dim())?;
    }
    let spec = super::finetune::policy_spec(
        &cfg,
        super::finetune::text_spec(&cfg, text_dim)?,
        action_stats,
        state_stats,
        &vae,
    );
    Ok(Policy::assemble(model, None, spec, path, device, opts)?)
}

/// One dataset frame as a policy sees it: the images of the policy's cameras, the raw proprio
/// row, the episode's task, and the ground-truth actions `t+o .. t+o+L−1` (`o` the family's
/// [`crate::policy::PolicyModel::action_offset`]: 0 for FastWAM, 1 for GE-Act; raw, each index
/// past the episode's end clamped to its last frame; `valid_steps` of them are inside it).
#[derive(Debug, Clone)]
pub struct DatasetFrame {
    /// One image per camera of the policy.
    pub images: BTreeMap<String, image::RgbImage>,
    /// The raw proprio row.
    pub state: Vec<f32>,
    /// The episode's (first) task string.
    pub task: String,
    /// `[L, a]` row-major raw actions, clamped at the episode's end.
    pub actions: Vec<f32>,
    /// Action steps inside the episode (`min(L, len − t − o)`, at least 1).
    pub valid_steps: usize,
}

/// Read frame `frame` of episode `episode` for `policy` (`predict`'s dataset mode, `eval`'s
/// windows); errors name the episode and frame.
pub fn dataset_frame(
    policy: &Policy,
    ds: &LeRobotDataset,
    episode: usize,
    frame: usize,
) -> anyhow::Result<DatasetFrame> {
    let ep = ds.episode(episode)?.clone();
    if frame >= ep.length {
        bail!(
            "--frame {frame}: episode {episode} has {} frames (0..{})",
            ep.length,
            ep.length - 1
        );
    }
    let mut images = BTreeMap::new();
    for cam in policy.cameras() {
        let mut f = ds.frames(episode, cam, &[frame])?;
        images.insert(cam.clone(), f.remove(0));
    }
    let spec = policy.spec();
    let (s, sd) = ds.column_f32(episode, &spec.state_key)?;
    let state = s[frame * sd..(frame + 1) * sd].to_vec();
    let (a, ad) = ds.column_f32(episode, &spec.action_key)?;
    let o = policy.model().action_offset();
    let actions = (0..policy.horizon())
        .flat_map(|i| {
            let f = (frame + o + i).min(ep.length - 1);
            a[f * ad..(f + 1) * ad].to_vec()
        })
        .collect();
    Ok(DatasetFrame {
        images,
        state,
        task: ep.tasks.first().cloned().unwrap_or_default(),
        actions,
        valid_steps: policy
            .horizon()
            .min(ep.length.saturating_sub(frame + o))
            .max(1),
    })
}

/// The observation from a dataset frame, and the ground-truth actions `t .. t+L−1` (clamped to
/// the episode end).
fn dataset_input(
    policy: &Policy,
    args: &PredictArgs,
) -> anyhow::Result<(PolicyInput, Vec<f32>, String)> {
    let (ds, root) = match &args.dataset {
        Some(d) => super::open_dataset("--dataset", d, args.revision.as_deref())?,
        None => {
            let d = &policy.spec().dataset;
            let s = d.to_string_lossy();
            if !d.is_dir() && !crate::hub::looks_like_repo_id(&s) {
                bail!(
                    "the policy was trained on the local dataset `{s}`, which is not on this \
                     machine: pass --dataset DIR (a LeRobot dataset root or a hub id), or give \
                     the observation with --image, --state and --prompt"
                );
            }
            super::open_dataset("--dataset (the policy's dataset)", d, None)?
        }
    };
    let f = dataset_frame(policy, &ds, args.episode, args.frame)?;
    let prompt = match &args.prompt {
        Some(p) => p.clone(),
        None => f.task,
    };
    let what = format!(
        "{} episode {} frame {}",
        root.display(),
        args.episode,
        args.frame
    );
    Ok((
        PolicyInput {
            images: f.images,
            state: f.state,
            prompt,
            seed: args.policy.seed,
        },
        f.actions,
        what,
    ))
}

/// The observation from `--image`, `--state`, `--prompt`.
fn given_input(policy: &Policy, args: &PredictArgs) -> anyhow::Result<PolicyInput> {
    let mut images = BTreeMap::new();
    for spec in &args.images {
        let (cam, file) = spec
            .split_once('=')
            .with_context(|| format!("--image {spec}: use CAMERA=FILE"))?;
        if !policy.cameras().iter().any(|c| c == cam) {
            bail!(
                "--image {spec}: camera `{cam}` is not one of the policy's cameras {:?}",
                policy.cameras()
            );
        }
        let img = image::open(file)
            .with_context(|| format!("--image {spec}: cannot read {file}"))?
            .to_rgb8();
        images.insert(cam.to_string(), img);
    }
    for cam in policy.cameras() {
        if !images.contains_key(cam) {
            bail!(
                "no --image for camera `{cam}` (the policy needs {:?})",
                policy.cameras()
            );
        }
    }
    let state = args
        .state
        .as_deref()
        .context("--state: give the raw proprio row, comma-separated")?
        .split(',')
        .map(|v| {
            v.trim()
                .parse::<f32>()
                .with_context(|| format!("--state: `{v}` is not a number"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let prompt = args
        .prompt
        .clone()
        .context("--prompt: give the task instruction")?;
    Ok(PolicyInput {
        images,
        state,
        prompt,
        seed: args.policy.seed,
    })
}

fn rows(v: &[f32], a: usize) -> Vec<Vec<f32>> {
    v.chunks(a).map(<[f32]>::to_vec).collect()
}

/// Run the command.
pub fn run(args: PredictArgs) -> anyhow::Result<PolicyOutput> {
    let device = parse_device(&args.policy.load.device)?;
    let t0 = std::time::Instant::now();
    let src = args.policy.source()?;
    let policy = load_policy(&src, &device, &args.policy.load.options()?)?;
    let source = src.label();
    let load_s = t0.elapsed().as_secs_f64();
    let given = !args.images.is_empty() || args.state.is_some();
    let (input, gt, what) = if given {
        (
            given_input(&policy, &args)?,
            None,
            "given images".to_string(),
        )
    } else {
        let (i, g, w) = dataset_input(&policy, &args)?;
        (i, Some(g), w)
    };
    let t1 = std::time::Instant::now();
    let out = policy.infer(&input)?;
    let infer_s = t1.elapsed().as_secs_f64();
    let a = out.action_dim;
    eprintln!(
        "predict: {source}, {} queries, {} sampler steps, seed {}; {what}; task {:?}",
        policy.num_queries(),
        policy.steps(),
        args.policy.seed,
        input.prompt
    );
    println!(
        "actions [{} x {}] (de-normalised{}):",
        out.horizon,
        a,
        if gt.is_some() {
            "; ground truth of the dataset in brackets"
        } else {
            ""
        }
    );
    for (i, r) in rows(&out.actions, a).iter().enumerate() {
        let p: Vec<String> = r.iter().map(|v| format!("{v:+.4}")).collect();
        match &gt {
            Some(g) => {
                let q: Vec<String> = g[i * a..(i + 1) * a]
                    .iter()
                    .map(|v| format!("{v:+.4}"))
                    .collect();
                println!("  {i:>3}: {}   [{}]", p.join(" "), q.join(" "));
            }
            None => println!("  {i:>3}: {}", p.join(" ")),
        }
    }
    let mse = gt.as_ref().map(|g| {
        let st = &policy.spec().action_stats;
        out.actions_normalized
            .iter()
            .zip(g)
            .enumerate()
            .map(|(i, (p, t))| {
                let d = (p - st.normalize(*t, i % a)) as f64;
                d * d
            })
            .sum::<f64>()
            / g.len() as f64
    });
    if let Some(m) = mse {
        println!("mse vs ground truth (normalised action space): {m:.4}");
    }
    println!("load {load_s:.2} s, inference {infer_s:.3} s");
    if let Some(p) = &args.out {
        let j = serde_json::json!({
            "source": source,
            "input": what,
            "prompt": input.prompt,
            "seed": args.policy.seed,
            "steps": policy.steps(),
            "num_queries": policy.num_queries(),
            "horizon": out.horizon,
            "action_dim": a,
            "actions": rows(&out.actions, a),
            "actions_normalized": rows(&out.actions_normalized, a),
            "ground_truth": gt.as_ref().map(|g| rows(g, a)),
            "mse_normalized": mse,
            "inference_s": infer_s,
        });
        crate::util::atomic_write(p, serde_json::to_string_pretty(&j)?.as_bytes())
            .with_context(|| format!("--out {}", p.display()))?;
        println!("wrote {}", p.display());
    }
    Ok(out)
}
