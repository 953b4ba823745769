//! `robust-wam export --checkpoint RUN/checkpoints/last --out DIR`: the inference checkpoint.
//! Keeps the WAM's tensors under their own key names and the K query tokens
//! (`robust_wam.queries`), drops the alignment head and the training state, and writes
//! `robust_wam.json` with what is needed to place the queries (T_f, C, cameras, Δ, the action-step
//! position of each query), plus the run's `policy.json` and `model_config.yaml` so the export is
//! a policy directory (`predict`, `serve`). A baseline run exports a plain WAM checkpoint.
//! Verifies that every kept tensor is bit-identical to the checkpoint's, that the export loads
//! strictly as a policy, and that actions sampled from it equal the training-time model's
//! (checkpoint WAM + queries placed from the run's config) for the same inputs and noise, bit for
//! bit in f32.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;

use crate::policy::{
    read_model_config, seeded_noise, Policy, MODEL_CONFIG, MODEL_WEIGHTS, POLICY_JSON, ROBUST_JSON,
};
use crate::robust::{RobustParams, KEY_HEAD_BIAS, KEY_HEAD_WEIGHT, KEY_QUERIES};
use crate::train::config::FinetuneConfig;
use crate::wam::fastwam::config::FastWamConfig;
use crate::wam::fastwam::{FastWam, FastWamObservation};
use crate::wam::WorldActionModel;

/// Arguments of `robust-wam export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A checkpoint directory (`RUN/checkpoints/last` or `RUN/checkpoints/000100`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory (created; must not hold an export already).
    #[arg(long, visible_alias = "output-dir")]
    pub out: PathBuf,
    /// The run's config (default: `config.yaml` two levels above the checkpoint).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Also write `fastwam.pt`: the WAM tensors in the reference's own checkpoint payload
    /// (`FastWAM.save_checkpoint`: `mot`, `proprio_encoder`, `step`, `torch_dtype`), loadable by
    /// the reference codebase. It holds no queries (the reference has none): for a baseline run
    /// it is the whole model.
    #[arg(long)]
    pub reference_pt: bool,
}

fn bytes(t: &BTreeMap<String, Tensor>) -> usize {
    t.values()
        .map(|t| t.elem_count() * t.dtype().size_in_bytes())
        .sum()
}

/// Run the command.
pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let ck = args
        .checkpoint
        .canonicalize()
        .with_context(|| format!("--checkpoint {}", args.checkpoint.display()))?;
    let cfg_path = args.config.clone().unwrap_or_else(|| {
        ck.parent()
            .and_then(Path::parent)
            .map(|r| r.join("config.yaml"))
            .unwrap_or_default()
    });
    let cfg = FinetuneConfig::load(&cfg_path, &[])
        .with_context(|| "the run's config (pass --config RUN/config.yaml)".to_string())?;
    let mp = ck.join("model.safetensors");
    let all: BTreeMap<String, Tensor> = candle_core::safetensors::load(&mp, &Device::Cpu)
        .with_context(|| format!("{}", mp.display()))?
        .into_iter()
        .collect();
    let bad = crate::util::non_finite_names(all.iter().map(|(k, t)| (k.as_str(), t)))?;
    if !bad.is_empty() {
        bail!(
            "{}: {} hold NaN or infinite values: the run diverged before this checkpoint was \
             saved (a run of this version never saves such a step); export an earlier \
             checkpoint, or train again with a lower optim.lr. Nothing was written",
            mp.display(),
            crate::util::name_some(&bad, all.len())
        );
    }
    if args.out.join(MODEL_WEIGHTS).exists() || args.out.join(POLICY_JSON).exists() {
        bail!(
            "{} already holds an export; choose another --out or remove it",
            args.out.display()
        );
    }
    if std::fs::read_dir(&args.out).is_ok_and(|mut d| d.next().is_some()) {
        bail!(
            "--out {} exists and is not empty; choose a new directory (the export is written \
             next to it and renamed into place)",
            args.out.display()
        );
    }
    let run_root = cfg_path.parent().map(Path::to_path_buf).unwrap_or_default();
    let (run_policy, run_mcfg) = (run_root.join(POLICY_JSON), run_root.join(MODEL_CONFIG));
    for f in [&run_policy, &run_mcfg] {
        if !f.is_file() {
            bail!(
                "{} is missing: the run predates policy export (finetune writes it at start); \
                 resume the run once with `finetune --resume` to write it",
                f.display()
            );
        }
    }
    let mut kept = BTreeMap::new();
    let mut dropped = BTreeMap::new();
    for (k, t) in &all {
        if k == KEY_HEAD_WEIGHT || k == KEY_HEAD_BIAS {
            dropped.insert(k.clone(), t.clone());
        } else {
            kept.insert(k.clone(), t.clone());
        }
    }
    let wam: HashMap<String, Tensor> = kept
        .iter()
        .filter(|(k, _)| k.as_str() != KEY_QUERIES)
        .map(|(k, t)| (k.clone(), t.clone()))
        .collect();
    let mcfg = read_model_config(&run_mcfg)?;
    // everything is written into a temporary sibling directory, verified there and renamed to
    // --out at the end: a failure or a kill never leaves a complete-looking export
    let staging = Staging::new(&args.out)?;
    let dir = staging.dir.clone();
    for (src, name) in [(&run_policy, POLICY_JSON), (&run_mcfg, MODEL_CONFIG)] {
        let bytes = std::fs::read(src).with_context(|| format!("{}", src.display()))?;
        let dst = dir.join(name);
        crate::util::atomic_write(&dst, &bytes).with_context(|| dst.display().to_string())?;
    }
    let out_model = dir.join(MODEL_WEIGHTS);
    crate::util::write_safetensors(&out_model, &kept, None)
        .with_context(|| format!("{}", out_model.display()))?;
    if let Some(q) = kept.get(KEY_QUERIES) {
        let r = &cfg.robust;
        let meta = serde_json::json!({
            "family": cfg.model.family,
            "K": q.dims()[0],
            "d": q.dims()[1],
            "T_f": r.t_f,
            "C": r.num_cameras(),
            "cameras": r.cameras,
            "frame_stride": r.frame_stride,
            "action_horizon": mcfg.action_horizon,
            "ablation": r.ablation,
            "query_index": "k = (j-1)*C + (c-1), 0-indexed, j = future frame 1..T_f, c = camera 1..C",
            "positions": r.query_positions(mcfg.action_horizon),
            "positions_meaning": "0-indexed action step tau_j - 1, tau_j = min(j*delta, L); null = identity rotation",
        });
        let mpath = dir.join(ROBUST_JSON);
        crate::util::atomic_write(&mpath, serde_json::to_string_pretty(&meta)?.as_bytes())
            .with_context(|| mpath.display().to_string())?;
    }
    // verification: strict load of the WAM keys, bit-identical tensors
    let back: BTreeMap<String, Tensor> = candle_core::safetensors::load(&out_model, &Device::Cpu)?
        .into_iter()
        .collect();
    for (k, t) in &kept {
        let b = back.get(k).with_context(|| format!("export lost `{k}`"))?;
        let same = t.dims() == b.dims()
            && t.dtype() == b.dtype()
            && (t
                .flatten_all()?
                .to_dtype(candle_core::DType::F64)?
                .to_vec1::<f64>()?
                == b.flatten_all()?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec1::<f64>()?);
        if !same {
            bail!("export of `{k}` differs from the checkpoint");
        }
    }
    let wam_for_pt = args.reference_pt.then(|| wam.clone());
    let max_diff = verify_actions(&dir, &mcfg, wam, &all, &cfg)?;
    if let Some(w) = wam_for_pt {
        let sp = ck.join("training_state/state.json");
        let state: crate::train::run::TrainingState = serde_json::from_str(
            &std::fs::read_to_string(&sp).with_context(|| sp.display().to_string())?,
        )
        .with_context(|| sp.display().to_string())?;
        let step = state.step as i64;
        let dt = crate::policy::weights_dtype(w.values());
        let m = FastWam::from_tensors(&mcfg, w, "checkpoint", &Device::Cpu, dt)?;
        let pt = dir.join("fastwam.pt");
        m.save_checkpoint(&pt, step)?;
        FastWam::load(&mcfg, &pt, &Device::Cpu, candle_core::DType::F32)
            .context("the written fastwam.pt does not load back")?;
        println!(
            "wrote {} (the reference's payload, step {step}; no queries)",
            args.out.join("fastwam.pt").display()
        );
    }
    staging.commit()?;
    for k in dropped.keys() {
        println!("dropped {k} {:?}", dropped[k].dims());
    }
    println!(
        "dropped the training state ({})",
        ck.join("training_state").display()
    );
    println!(
        "verified: the export loads strictly as a policy; actions sampled from it equal the \
         training-time model's for the same inputs and noise (max |Δ| = {max_diff:e})"
    );
    println!(
        "export {}: {} tensors, {:.2} MB (checkpoint model {:.2} MB); {}",
        args.out.display(),
        kept.len(),
        bytes(&kept) as f64 / 1e6,
        bytes(&all) as f64 / 1e6,
        if kept.contains_key(KEY_QUERIES) {
            "with robust_wam.queries + robust_wam.json"
        } else {
            "a plain WAM checkpoint (baseline run)"
        }
    );
    Ok(())
}

/// The export's temporary directory `.<out>.partial` beside `--out`: removed on drop unless
/// [`Staging::commit`] renamed it to `--out`.
struct Staging {
    dir: PathBuf,
    out: PathBuf,
    done: bool,
}

impl Staging {
    fn new(out: &Path) -> anyhow::Result<Self> {
        let dir = crate::util::partial_path(out);
        if dir.exists() {
            std::fs::remove_dir_all(&dir)
                .with_context(|| format!("removing a stale {}", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
        Ok(Self {
            dir,
            out: out.to_path_buf(),
            done: false,
        })
    }

    /// Rename the finished export to `--out` (an empty `--out` is replaced).
    fn commit(mut self) -> anyhow::Result<()> {
        if self.out.is_dir() {
            std::fs::remove_dir(&self.out)
                .with_context(|| format!("--out {} (not empty?)", self.out.display()))?;
        }
        std::fs::rename(&self.dir, &self.out).with_context(|| {
            format!("renaming {} to {}", self.dir.display(), self.out.display())
        })?;
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// Seeded `N(0, 1)` values of a shape (the verification's synthetic inputs).
fn randn(seed: u64, dims: &[usize], dev: &Device) -> anyhow::Result<Tensor> {
    let n: usize = dims.iter().product();
    Ok(seeded_noise(seed, (1, 1, n), dev)?.reshape(dims)?)
}

/// Sample actions from the export (loaded as a policy) and from the training-time model (the
/// checkpoint's WAM tensors + its queries placed by the run's config) for the same synthetic
/// observation and noise; they must be bit-identical. Returns the max |Δ| (0).
fn verify_actions(
    out: &Path,
    mcfg: &FastWamConfig,
    wam: HashMap<String, Tensor>,
    all: &BTreeMap<String, Tensor>,
    cfg: &FinetuneConfig,
) -> anyhow::Result<f64> {
    let dev = Device::Cpu;
    let policy = Policy::load(out, &dev).context("the export does not load as a policy")?;
    // the training-time model in its training dtype (bf16 for a bf16 run)
    let dtype = crate::policy::weights_dtype(wam.values());
    let train_model = FastWam::from_tensors(mcfg, wam, "checkpoint", &dev, dtype)
        .context("the checkpoint's WAM does not load strictly into the model")?;
    let extra = if cfg.robust.num_queries() > 0 {
        let p = RobustParams::from_tensors(all, &cfg.robust, train_model.action_width(), dtype)?;
        Some(p.extra_tokens(&cfg.robust, train_model.action_horizon())?)
    } else {
        None
    };
    let v = &mcfg.video_dit_config;
    let [h, w] = policy.spec().image_size;
    let c = policy.spec().video_cameras.len();
    let text_len = policy.spec().text.context_len();
    let obs = FastWamObservation {
        first_frame_latents: randn(1, &[1, v.in_dim, 1, h / 16, w * c / 16], &dev)?,
        context: randn(2, &[1, text_len, v.text_dim], &dev)?,
        context_mask: Tensor::ones((1, text_len), candle_core::DType::U8, &dev)?,
        proprio: randn(3, &[1, mcfg.proprio_dim], &dev)?,
    };
    let noise = seeded_noise(42, (1, policy.horizon(), policy.action_dim()), &dev)?;
    let a = policy
        .sample(&obs, &noise)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let b = train_model
        .sample_actions(&obs, &noise, policy.steps(), extra.as_ref())?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let max = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() as f64)
        .fold(0.0, f64::max);
    if a.iter().zip(&b).any(|(x, y)| x.to_bits() != y.to_bits()) {
        bail!(
            "actions sampled from the export differ from the training-time model's \
             (max |Δ| = {max:e}); the export is not usable"
        );
    }
    Ok(max)
}
