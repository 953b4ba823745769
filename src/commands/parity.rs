//! `robust-wam parity`: run one reference fixture case (layout of `shared/fixtures/fastwam/`:
//! weights file + case JSON + case safetensors with `input.*` / `output.*` / `grad.*`) through our
//! FastWAM and print the max absolute and relative error of every output; exit non-zero when any
//! output is outside `|ours − ref| ≤ tol + tol·|ref|`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::robust::fixture::ROBUST_CASES;
use crate::wam::fastwam::fixture::{run_case, CASES};

/// Arguments of `robust-wam parity`.
#[derive(Debug, Args)]
pub struct ParityArgs {
    /// Fixture directory (holds `fastwam_weights.safetensors`, `<case>.json`, `<case>.safetensors`).
    #[arg(long)]
    pub fixture_dir: PathBuf,
    /// Case: mot_forward, training_loss, action_sampling, vae_encode, robust_training_loss,
    /// robust_ablation_no_temporal_pe; `all` runs every built case.
    #[arg(long)]
    pub case: String,
    /// atol = rtol.
    #[arg(long, default_value_t = 1e-4)]
    pub tolerance: f64,
    /// Print every compared tensor (default: outputs, gradients summarised).
    #[arg(long)]
    pub verbose: bool,
}

/// Run the command.
pub fn run(args: ParityArgs) -> anyhow::Result<()> {
    let cases: Vec<&str> = if args.case == "all" {
        CASES.iter().chain(ROBUST_CASES).copied().collect()
    } else {
        vec![args.case.as_str()]
    };
    let mut failed = vec![];
    for case in cases {
        let res = if ROBUST_CASES.contains(&case) {
            crate::robust::fixture::run_case(&args.fixture_dir, case, args.tolerance)
                .map_err(anyhow::Error::from)
        } else {
            run_case(&args.fixture_dir, case, args.tolerance).map_err(anyhow::Error::from)
        }
        .with_context(|| format!("parity case `{case}` in {}", args.fixture_dir.display()))?;
        println!("case {case} (tolerance {:.0e}):", args.tolerance);
        println!(
            "  {:<52} {:>8} {:>11} {:>11}  ok",
            "tensor", "numel", "max_abs", "max_rel"
        );
        let (grads, rest): (Vec<_>, Vec<_>) = res.iter().partition(|c| c.name.starts_with("grad."));
        for c in &rest {
            if args.verbose || c.name.starts_with("output.") || !c.pass {
                println!(
                    "  {:<52} {:>8} {:>11.3e} {:>11.3e}  {}",
                    c.name,
                    c.numel,
                    c.max_abs,
                    c.max_rel,
                    if c.pass { "yes" } else { "NO" }
                );
            }
        }
        let shown_inter = rest
            .iter()
            .filter(|c| !c.name.starts_with("output."))
            .count();
        if !args.verbose && shown_inter > 0 {
            let worst = rest
                .iter()
                .filter(|c| !c.name.starts_with("output."))
                .map(|c| (c.max_abs, c.max_rel))
                .fold((0f64, 0f64), |a, b| (a.0.max(b.0), a.1.max(b.1)));
            println!(
                "  {:<52} {:>8} {:>11.3e} {:>11.3e}  {}",
                format!("intermediate.* ({shown_inter} tensors, worst)"),
                "",
                worst.0,
                worst.1,
                if rest.iter().all(|c| c.pass) {
                    "yes"
                } else {
                    "NO"
                }
            );
        }
        if !grads.is_empty() {
            for c in &grads {
                if args.verbose || !c.pass {
                    println!(
                        "  {:<52} {:>8} {:>11.3e} {:>11.3e}  {}",
                        c.name,
                        c.numel,
                        c.max_abs,
                        c.max_rel,
                        if c.pass { "yes" } else { "NO" }
                    );
                }
            }
            let worst = grads
                .iter()
                .map(|c| (c.max_abs, c.max_rel))
                .fold((0f64, 0f64), |a, b| (a.0.max(b.0), a.1.max(b.1)));
            println!(
                "  {:<52} {:>8} {:>11.3e} {:>11.3e}  {}",
                format!("grad.* ({} tensors, worst)", grads.len()),
                "",
                worst.0,
                worst.1,
                if grads.iter().all(|c| c.pass) {
                    "yes"
                } else {
                    "NO"
                }
            );
        }
        let bad: Vec<String> = res
            .iter()
            .filter(|c| !c.pass)
            .map(|c| c.name.clone())
            .collect();
        if bad.is_empty() {
            println!(
                "  PASS: {} tensors within {:.0e}",
                res.len(),
                args.tolerance
            );
        } else {
            println!(
                "  FAIL: {} of {} tensors outside {:.0e}",
                bad.len(),
                res.len(),
                args.tolerance
            );
            failed.push(format!("{case}: {}", bad.join(", ")));
        }
    }
    if !failed.is_empty() {
        anyhow::bail!(
            "parity above tolerance {:.0e}:\n{}",
            args.tolerance,
            failed.join("\n")
        );
    }
    Ok(())
}
