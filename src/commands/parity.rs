//! `robust-wam parity`: run one reference fixture case (layout of `shared/fixtures/fastwam/`:
//! weights file + case JSON + case safetensors with `input.*` / `output.*` / `grad.*`) through our
//! FastWAM and print the max absolute and relative error of every output; exit non-zero when any
//! output is outside `|ours − ref| ≤ tol + tol·|ref|`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;

use crate::robust::fixture::ROBUST_CASES;
use crate::wam::fastwam::fixture::{run_case, Comparison, CASES};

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
        let (outputs, rest): (Vec<&Comparison>, Vec<&Comparison>) =
            res.iter().partition(|c| c.name.starts_with("output."));
        let (grads, inter): (Vec<&Comparison>, Vec<&Comparison>) =
            rest.into_iter().partition(|c| c.name.starts_with("grad."));
        for c in &outputs {
            print_row(&c.name, &c.numel.to_string(), c.max_abs, c.max_rel, c.pass);
        }
        for (label, group) in [("intermediate.*", &inter), ("grad.*", &grads)] {
            if group.is_empty() {
                continue;
            }
            if args.verbose {
                for c in group.iter() {
                    print_row(&c.name, &c.numel.to_string(), c.max_abs, c.max_rel, c.pass);
                }
                continue;
            }
            for c in group.iter().filter(|c| !c.pass) {
                print_row(&c.name, &c.numel.to_string(), c.max_abs, c.max_rel, c.pass);
            }
            let abs = group.iter().map(|c| c.max_abs).fold(0f64, f64::max);
            let rel = group.iter().map(|c| c.max_rel).fold(0f64, f64::max);
            let name = format!("{label} ({} tensors, worst)", group.len());
            print_row(&name, "", abs, rel, group.iter().all(|c| c.pass));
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

fn print_row(name: &str, numel: &str, max_abs: f64, max_rel: f64, ok: bool) {
    println!(
        "  {name:<52} {numel:>8} {max_abs:>11.3e} {max_rel:>11.3e}  {}",
        if ok { "yes" } else { "NO" }
    );
}
