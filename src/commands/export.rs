//! `robust-wam export --checkpoint RUN/checkpoints/last --out DIR`: the inference checkpoint.
//! Keeps the WAM's tensors under their own key names and the K query tokens
//! (`robust_wam.queries`), drops the alignment head and the training state, and writes
//! `robust_wam.json` with what is needed to place the queries (T_f, C, cameras, Δ, the action-step
//! position of each query). A baseline run exports a plain WAM checkpoint. Verifies that the
//! exported WAM loads strictly into the family's model and that every kept tensor is bit-identical
//! to the checkpoint's.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use clap::Args;

use crate::robust::{KEY_HEAD_BIAS, KEY_HEAD_WEIGHT, KEY_QUERIES};
use crate::train::config::FinetuneConfig;
use crate::wam::fastwam::config::FastWamConfig;
use crate::wam::fastwam::FastWam;

/// Arguments of `robust-wam export`.
#[derive(Debug, Args)]
pub struct ExportArgs {
    /// A checkpoint directory (`RUN/checkpoints/last` or `RUN/checkpoints/000100`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory (created; must not hold an export already).
    #[arg(long)]
    pub out: PathBuf,
    /// The run's config (default: `config.yaml` two levels above the checkpoint).
    #[arg(long)]
    pub config: Option<PathBuf>,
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
    if args.out.join("model.safetensors").exists() {
        bail!(
            "{} already holds an export; choose another --out or remove it",
            args.out.display()
        );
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
    let mtext = std::fs::read_to_string(&cfg.model.config)
        .with_context(|| format!("model.config {}", cfg.model.config.display()))?;
    let mcfg: FastWamConfig = serde_yaml::from_str(&mtext)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let out_model = args.out.join("model.safetensors");
    let kept_map: HashMap<String, Tensor> = kept.clone().into_iter().collect();
    crate::util::atomic_write_with(&out_model, |tmp| {
        candle_core::safetensors::save(&kept_map, tmp).map_err(std::io::Error::other)
    })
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
        let mpath = args.out.join("robust_wam.json");
        crate::util::atomic_write(&mpath, serde_json::to_string_pretty(&meta)?.as_bytes())?;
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
    FastWam::from_tensors(
        &mcfg,
        wam,
        &out_model.display().to_string(),
        &Device::Cpu,
        candle_core::DType::F32,
    )
    .context("the exported WAM does not load strictly into the model")?;
    for k in dropped.keys() {
        println!("dropped {k} {:?}", dropped[k].dims());
    }
    println!(
        "dropped the training state ({})",
        ck.join("training_state").display()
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
