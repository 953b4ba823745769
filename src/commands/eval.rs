//! `robust-wam eval --checkpoint A [--checkpoint B ...] --dataset D --suite S --out DIR`:
//! offline robustness of exported policies on held-out episodes. Samples action chunks for
//! windows of the held-out episodes (the split the exports record, or `--episodes`) under InD
//! and every (axis, severity) of the suite — the same perturbed frames and sampler noise for
//! every checkpoint — and writes `eval.json`, `eval.csv`, `eval.md` (checkpoints side by side,
//! one row per axis) and `eval.png` (grouped bars). Every `(checkpoint, axis, severity)` cell
//! is cached in `DIR/cells/` (atomically, keyed by a hash of what it depends on), so a killed
//! eval continues where it stopped and a second run recomputes nothing (see `docs/eval.md`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;

use super::predict::{PolicyLoadArgs, PolicySource};
use super::PolicyLocation;
use crate::data::LeRobotDataset;
use crate::eval::suite::{Suite, IND};
use crate::eval::{checkpoint_sha, conditions, rel, spread_windows, CheckpointResult, Evaluator};
use crate::policy::{PolicySpec, POLICY_JSON};
use crate::util::{parse_device, Progress, ProgressMode};

/// Arguments of `robust-wam eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A policy, as for `predict`: an export, a training checkpoint (`RUN/checkpoints/last`,
    /// exported in memory), a run directory, or a Hugging Face id of an uploaded export. Repeat
    /// to compare checkpoints side by side, e.g. a baseline and a Robust-WAM export.
    #[arg(long = "checkpoint", required = true, value_name = "POLICY")]
    pub checkpoints: Vec<String>,
    /// The LeRobot dataset the windows come from: a dataset root or a Hugging Face dataset id
    /// `org/name[@revision]` (default: the one the first checkpoint was trained on, from its
    /// policy.json).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// The dataset revision of a hub `--dataset` (branch, tag or commit).
    #[arg(long, requires = "dataset")]
    pub revision: Option<String>,
    /// The perturbation suite (YAML), e.g. configs/eval/libero_plus_like.yaml.
    #[arg(long)]
    pub suite: PathBuf,
    /// Output directory (created; its cells/ cache makes a re-run resume).
    #[arg(long, visible_alias = "output-dir")]
    pub out: PathBuf,
    /// Episodes to evaluate, comma-separated, or `all` (default: the held-out episodes the
    /// checkpoints record from their run's data.split).
    #[arg(long)]
    pub episodes: Option<String>,
    /// Windows (start frames) spread evenly over the evaluated episodes' frames.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u64).range(1..))]
    pub windows: u64,
    /// Only these severity levels, comma-separated (default: the suite's).
    #[arg(long)]
    pub severities: Option<String>,
    /// Only these axes of the suite, comma-separated (default: all).
    #[arg(long)]
    pub axes: Option<String>,
    /// Seed of the perturbations and the sampler noise (default: the suite's `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Windows per forward pass.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u64).range(1..))]
    pub batch_size: u64,
    /// Sampler steps, VAE, on-the-fly text encoder and device, as for `predict` (applied to
    /// every checkpoint).
    #[command(flatten)]
    pub load: PolicyLoadArgs,
    /// Progress display: a bar on a terminal, plain lines otherwise (auto), or forced.
    #[arg(long, value_enum, default_value_t = ProgressMode::Auto)]
    pub progress: ProgressMode,
}

fn parse_list<T: std::str::FromStr>(flag: &str, s: &str) -> anyhow::Result<Vec<T>> {
    s.split(',')
        .filter(|x| !x.trim().is_empty())
        .map(|x| {
            x.trim()
                .parse::<T>()
                .map_err(|_| anyhow::anyhow!("{flag} {s}: `{x}` is not valid"))
        })
        .collect()
}

/// Refuse a checkpoint whose cameras, state width or action width do not fit the dataset,
/// naming both values.
fn check_fits(dir: &str, spec: &PolicySpec, ds: &LeRobotDataset) -> anyhow::Result<()> {
    let cams = ds.camera_keys();
    for c in &spec.video_cameras {
        if !cams.contains(c) {
            bail!(
                "--checkpoint {dir}: its camera `{c}` (cameras {:?}) is not in the dataset {} \
                 (cameras {cams:?}); evaluate it on a dataset with its cameras",
                spec.video_cameras,
                ds.root().display()
            );
        }
    }
    for (what, key, want) in [
        ("state", &spec.state_key, spec.state_stats.dim()),
        ("action", &spec.action_key, spec.action_stats.dim()),
    ] {
        match ds.feature(key) {
            None => bail!(
                "--checkpoint {dir}: its {what} column `{key}` is not in the dataset {} (numeric \
                 columns {:?})",
                ds.root().display(),
                ds.numeric_keys()
            ),
            Some(f) if f.dim() != want => bail!(
                "--checkpoint {dir}: its {what} width is {want} (`{key}`), but the dataset {} has \
                 `{key}` {} wide; evaluate it on the dataset it was trained for",
                ds.root().display(),
                f.dim()
            ),
            _ => {}
        }
    }
    Ok(())
}

/// The episodes to evaluate: `--episodes`, or the held-out split every checkpoint records.
fn episodes(
    args: &EvalArgs,
    specs: &[Located],
    ds: &LeRobotDataset,
) -> anyhow::Result<(Vec<usize>, String)> {
    let known: Vec<usize> = ds.episodes().iter().map(|e| e.index).collect();
    if let Some(e) = &args.episodes {
        if e.trim() == "all" {
            return Ok((known, "all episodes (--episodes all)".into()));
        }
        let list: Vec<usize> = parse_list("--episodes", e)?;
        if list.is_empty() {
            bail!("--episodes {e}: list at least one episode");
        }
        if let Some(x) = list.iter().find(|x| !known.contains(x)) {
            bail!(
                "--episodes {e}: episode {x} is not in the dataset {} ({} episodes: {:?})",
                ds.root().display(),
                known.len(),
                known
            );
        }
        return Ok((list, "--episodes".into()));
    }
    let mut held: Option<Vec<usize>> = None;
    for Located {
        label: dir,
        spec: s,
        ..
    } in specs
    {
        let Some(split) = &s.split else {
            bail!(
                "--checkpoint {dir}: its run recorded no held-out split (no data.split in its \
                 finetune config), so eval cannot tell which episodes it never trained on; pass \
                 --episodes LIST (or --episodes all), or train with data.split"
            );
        };
        match &held {
            None => held = Some(split.eval_episodes.clone()),
            Some(h) if *h != split.eval_episodes => bail!(
                "--checkpoint {dir} holds out episodes {:?}, the first checkpoint {:?}; pass \
                 --episodes LIST to evaluate them on the same episodes",
                split.eval_episodes,
                h
            ),
            _ => {}
        }
    }
    let held = held.expect("at least one checkpoint");
    if let Some(x) = held.iter().find(|x| !known.contains(x)) {
        bail!(
            "the checkpoints' held-out episode {x} is not in the dataset {}; pass --dataset (the \
             run's dataset) or --episodes",
            ds.root().display()
        );
    }
    Ok((held, "the checkpoints' held-out split (data.split)".into()))
}

/// A `--checkpoint` located ([`super::locate_policy`]) with its `policy.json` read (an export's
/// own, or a training checkpoint's run's), before any weights are loaded.
struct Located {
    location: PolicyLocation,
    label: String,
    spec: PolicySpec,
}

impl Located {
    fn new(arg: &str) -> anyhow::Result<Self> {
        let (location, label) = super::locate_policy(arg)?;
        let pj = match &location {
            PolicyLocation::Export(d) => d.join(POLICY_JSON),
            PolicyLocation::Training(ck) => super::export::checkpoint_run_root(ck)
                .with_context(|| format!("--checkpoint {arg}"))?
                .join(POLICY_JSON),
        };
        let spec = PolicySpec::read(&pj).with_context(|| format!("--checkpoint {arg}"))?;
        Ok(Self {
            location,
            label,
            spec,
        })
    }

    /// The directory whose files identify the weights (the export, or the checkpoint).
    fn dir(&self) -> &Path {
        match &self.location {
            PolicyLocation::Export(d) | PolicyLocation::Training(d) => d,
        }
    }
}

/// Run the command.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let mut suite = Suite::load(&args.suite).map_err(anyhow::Error::msg)?;
    if let Some(a) = &args.axes {
        let names: Vec<String> = parse_list("--axes", a)?;
        suite.select_axes(&names).map_err(anyhow::Error::msg)?;
    }
    if let Some(s) = &args.severities {
        suite.severities = parse_list("--severities", s)?;
        suite
            .validate()
            .map_err(|e| anyhow::anyhow!("--severities {s}: {e}"))?;
    }
    let seed = args.seed.unwrap_or(suite.seed);
    let mut specs = vec![];
    for c in &args.checkpoints {
        specs.push(Located::new(c)?);
    }
    let (ds, root) = match &args.dataset {
        Some(d) => super::open_dataset("--dataset", d, args.revision.as_deref())?,
        None => {
            let d = &specs[0].spec.dataset;
            let s = d.to_string_lossy();
            if !d.is_dir() && !crate::hub::looks_like_repo_id(&s) {
                bail!(
                    "--checkpoint {}: its policy was trained on the local dataset `{s}`, which \
                     is not on this machine: pass --dataset DIR (a LeRobot dataset root or a hub \
                     id)",
                    specs[0].label
                );
            }
            super::open_dataset("--dataset (the first checkpoint's dataset)", d, None)?
        }
    };
    // every checkpoint is checked before any weights are loaded
    for l in &specs {
        check_fits(&l.label, &l.spec, &ds)?;
    }
    let (eps, eps_from) = episodes(&args, &specs, &ds)?;
    let windows = spread_windows(&ds, &eps, args.windows as usize)?;
    let device = parse_device(&args.load.device)?;
    let opts = args.load.options()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    let conds = conditions(&suite);
    eprintln!(
        "eval: suite `{}` ({} axes × levels {:?} + InD), {} windows of episodes {:?} ({eps_from}), \
         seed {seed}, {} checkpoint(s)",
        suite.name,
        suite.axes.len(),
        suite.severities,
        windows.len(),
        eps,
        args.checkpoints.len()
    );
    let mut progress = Progress::new(
        "eval",
        "cells",
        (conds.len() * specs.len()) as u64,
        0,
        args.progress,
    );
    let mut results: Vec<CheckpointResult> = vec![];
    let (mut computed, mut cached) = (0usize, 0usize);
    for l in &specs {
        let policy = super::predict::load_policy(
            &PolicySource::Located(l.location.clone(), l.label.clone()),
            &device,
            &opts,
        )?;
        let dir = l.dir();
        let sha = checkpoint_sha(dir)?;
        let cells_dir = args.out.join("cells").join(&sha[..16]);
        let ev = Evaluator::new(
            &policy,
            sha.clone(),
            &ds,
            &windows,
            seed,
            args.batch_size as usize,
            cells_dir,
        )
        .with_context(|| format!("--checkpoint {}", l.label))?;
        let mut cells = vec![];
        for (axis, perts, s) in &conds {
            let (c, fresh) = ev
                .cell(axis, perts, *s)
                .with_context(|| format!("--checkpoint {} axis {axis} level {s}", l.label))?;
            if fresh {
                computed += 1;
            } else {
                cached += 1;
            }
            cells.push(c);
            progress.inc(1);
        }
        let base = l.label.clone();
        let mut label = base.clone();
        let mut k = 2;
        while results.iter().any(|r| r.label == label) {
            label = format!("{base}-{k}");
            k += 1;
        }
        results.push(CheckpointResult {
            label,
            path: dir.to_path_buf(),
            sha256: sha,
            num_queries: policy.num_queries(),
            cells,
        });
    }
    progress.finish();
    eprintln!(
        "cells: {computed} computed, {cached} from {}",
        args.out.join("cells").display()
    );
    let meta = Meta {
        suite: &suite,
        suite_path: &args.suite,
        dataset: &root,
        episodes: &eps,
        episodes_from: &eps_from,
        windows: &windows,
        seed,
    };
    let md = write_reports(&args.out, &meta, &results)?;
    print!("{md}");
    for f in ["eval.json", "eval.csv", "eval.md", "eval.png"] {
        println!("wrote {}", args.out.join(f).display());
    }
    Ok(())
}

/// What the reports say about the run.
struct Meta<'a> {
    suite: &'a Suite,
    suite_path: &'a Path,
    dataset: &'a Path,
    episodes: &'a [usize],
    episodes_from: &'a str,
    windows: &'a [(usize, usize)],
    seed: u64,
}

fn pct(x: f64) -> String {
    format!("{:+.1}%", 100.0 * x)
}

/// Write eval.json, eval.csv, eval.md and eval.png (each atomically); the markdown.
fn write_reports(out: &Path, m: &Meta, res: &[CheckpointResult]) -> anyhow::Result<String> {
    let axes: Vec<&str> = m.suite.axes.iter().map(|a| a.name.as_str()).collect();
    // eval.json
    let cks: Vec<serde_json::Value> = res
        .iter()
        .map(|r| {
            let (im, if_) = r.ind();
            let mut ax = serde_json::Map::new();
            for a in &axes {
                let (mm, mf) = r.axis(a);
                let mut levels = serde_json::Map::new();
                for &s in &m.suite.severities {
                    if let Some((lm, lf)) = r.level(a, s) {
                        levels.insert(
                            s.to_string(),
                            serde_json::json!({"mse": lm, "first_step": lf,
                                "mse_rel_ind": rel(lm, im), "first_step_rel_ind": rel(lf, if_)}),
                        );
                    }
                }
                ax.insert(
                    a.to_string(),
                    serde_json::json!({"mse": mm, "first_step": mf, "mse_rel_ind": rel(mm, im),
                        "first_step_rel_ind": rel(mf, if_), "levels": levels}),
                );
            }
            serde_json::json!({
                "label": r.label, "path": r.path, "sha256": r.sha256,
                "num_queries": r.num_queries,
                "ind": {"mse": im, "first_step": if_},
                "ood_mean": {"mse": ood(r, &axes).0, "first_step": ood(r, &axes).1},
                "axes": ax,
                "cells": r.cells,
            })
        })
        .collect();
    let j = serde_json::json!({
        "suite": m.suite,
        "suite_file": m.suite_path,
        "dataset": m.dataset,
        "episodes": m.episodes,
        "episodes_from": m.episodes_from,
        "windows": m.windows,
        "seed": m.seed,
        "metric": "normalised action MSE (each policy's own min/max action statistics), over the \
                   valid steps of the chunk (mse) and its first step (first_step); an axis is the \
                   mean over its perturbations and levels; *_rel_ind = (x - InD) / InD",
        "checkpoints": cks,
    });
    let p = out.join("eval.json");
    crate::util::atomic_write(&p, serde_json::to_string_pretty(&j)?.as_bytes())
        .with_context(|| p.display().to_string())?;
    // eval.csv: a row per (checkpoint, axis, level, perturbation) and per cell (`all`)
    let mut csv = String::from(
        "checkpoint,axis,severity,perturbation,windows,mse,first_step,mse_rel_ind,first_step_rel_ind\n",
    );
    for r in res {
        let (im, if_) = r.ind();
        for c in &r.cells {
            let (cm, cf) = c.means();
            let n = c.perturbations.first().map_or(0, |p| p.mse.len());
            let _ = writeln!(
                csv,
                "{},{},{},all,{n},{cm:.6},{cf:.6},{:.6},{:.6}",
                r.label,
                c.axis,
                c.severity,
                rel(cm, im),
                rel(cf, if_)
            );
            if c.perturbations.len() > 1 {
                for p in &c.perturbations {
                    let pm = p.mse.iter().sum::<f64>() / p.mse.len().max(1) as f64;
                    let pf = p.first.iter().sum::<f64>() / p.first.len().max(1) as f64;
                    let _ = writeln!(
                        csv,
                        "{},{},{},{},{},{pm:.6},{pf:.6},{:.6},{:.6}",
                        r.label,
                        c.axis,
                        c.severity,
                        p.name,
                        p.mse.len(),
                        rel(pm, im),
                        rel(pf, if_)
                    );
                }
            }
        }
    }
    let p = out.join("eval.csv");
    crate::util::atomic_write(&p, csv.as_bytes()).with_context(|| p.display().to_string())?;
    // eval.md
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# robust-wam eval: suite `{}`\n\n{} windows of episodes {:?} of {} ({}); seed {}; \
         levels {:?}.\n",
        m.suite.name,
        m.windows.len(),
        m.episodes,
        m.dataset.display(),
        m.episodes_from,
        m.seed,
        m.suite.severities
    );
    let header = |md: &mut String| {
        let _ = write!(md, "| axis |");
        for r in res {
            let _ = write!(md, " {} |", r.label);
        }
        let _ = write!(md, "\n|---|");
        for _ in res {
            let _ = write!(md, "---|");
        }
        md.push('\n');
    };
    for (title, pick) in [
        (
            "Normalised action MSE (chunk), mean over levels; relative change from InD in brackets",
            0usize,
        ),
        (
            "First-step error (normalised action MSE of the first action)",
            1,
        ),
    ] {
        let _ = writeln!(md, "{title}:\n");
        header(&mut md);
        let get = |x: (f64, f64)| if pick == 0 { x.0 } else { x.1 };
        let _ = write!(md, "| {IND} |");
        for r in res {
            let _ = write!(md, " {:.4} |", get(r.ind()));
        }
        md.push('\n');
        for a in &axes {
            let _ = write!(md, "| {a} |");
            for r in res {
                let (v, i) = (get(r.axis(a)), get(r.ind()));
                let _ = write!(md, " {v:.4} ({}) |", pct(rel(v, i)));
            }
            md.push('\n');
        }
        let _ = write!(md, "| mean OOD |");
        for r in res {
            let (v, i) = (get(ood(r, &axes)), get(r.ind()));
            let _ = write!(md, " {v:.4} ({}) |", pct(rel(v, i)));
        }
        md.push_str("\n\n");
    }
    let _ = writeln!(md, "Normalised action MSE per level:\n");
    let _ = write!(md, "| axis | level |");
    for r in res {
        let _ = write!(md, " {} |", r.label);
    }
    let _ = write!(md, "\n|---|---|");
    for _ in res {
        let _ = write!(md, "---|");
    }
    md.push('\n');
    for a in &axes {
        for &s in &m.suite.severities {
            let _ = write!(md, "| {a} | {s} |");
            for r in res {
                match r.level(a, s) {
                    Some((v, _)) => {
                        let _ = write!(md, " {v:.4} ({}) |", pct(rel(v, r.ind().0)));
                    }
                    None => md.push_str(" – |"),
                }
            }
            md.push('\n');
        }
    }
    let p = out.join("eval.md");
    crate::util::atomic_write(&p, md.as_bytes()).with_context(|| p.display().to_string())?;
    // eval.png
    let mut cats = vec![IND.to_string()];
    cats.extend(axes.iter().map(|a| a.to_string()));
    let series: Vec<(String, Vec<Option<f64>>)> = res
        .iter()
        .map(|r| {
            let mut v = vec![Some(r.ind().0)];
            v.extend(axes.iter().map(|a| Some(r.axis(a).0)));
            (r.label.clone(), v)
        })
        .collect();
    crate::plot::bar_chart(
        &out.join("eval.png"),
        &format!(
            "robust-wam eval: {} ({} windows)",
            m.suite.name,
            m.windows.len()
        ),
        "perturbation axis (mean over levels)",
        "normalised action MSE",
        &cats,
        &series,
    )?;
    Ok(md)
}

/// `(mse, first)` averaged over the axes.
fn ood(r: &CheckpointResult, axes: &[&str]) -> (f64, f64) {
    let n = axes.len().max(1) as f64;
    let v: Vec<(f64, f64)> = axes.iter().map(|a| r.axis(a)).collect();
    (
        v.iter().map(|x| x.0).sum::<f64>() / n,
        v.iter().map(|x| x.1).sum::<f64>() / n,
    )
}
