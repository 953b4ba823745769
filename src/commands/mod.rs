//! One module per `robust-wam` subcommand; [`Cli`] is the clap entry point.

use clap::{Parser, Subcommand};

pub mod encode_text;
pub mod eval;
pub mod export;
pub mod extract_targets;
pub mod finetune;
pub mod parity;
pub mod predict;
pub mod serve;

/// Post-train video World-Action Models with Robust-WAM.
#[derive(Debug, Parser)]
#[command(name = "robust-wam", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the frozen DINOv3 teacher over a LeRobot dataset and write its CLS targets.
    ExtractTargets(extract_targets::ExtractTargetsArgs),
    /// Embed task strings with FastWAM's umT5 text encoder into the reference's cache format.
    EncodeText(encode_text::EncodeTextArgs),
    /// Post-train a WAM with L_WAM + λ_align·L_align (or an ablation); exact --resume.
    Finetune(finetune::FinetuneArgs),
    /// Write the inference checkpoint: the WAM + queries, without the alignment head or training state.
    Export(export::ExportArgs),
    /// Sample an action chunk from an exported (or base) checkpoint for a dataset frame or given inputs.
    Predict(predict::PredictArgs),
    /// Serve an exported checkpoint over openpi's websocket protocol (openpi-client, LIBERO).
    Serve(serve::ServeArgs),
    /// Robustness of exported checkpoints on held-out episodes under a perturbation suite, side by side.
    Eval(eval::EvalArgs),
    /// Compare our model against a reference fixture case; exits non-zero above the tolerance.
    Parity(parity::ParityArgs),
}

impl Cli {
    /// Run the parsed subcommand.
    pub fn run(self) -> anyhow::Result<()> {
        // a typo in the kernel switch is refused, not silently ignored
        crate::nn::kernels::generic_from_env().map_err(anyhow::Error::msg)?;
        match self.command {
            Command::ExtractTargets(args) => extract_targets::run(args).map(|_| ()),
            Command::EncodeText(args) => encode_text::run(args).map(|_| ()),
            Command::Finetune(args) => finetune::run(args),
            Command::Export(args) => export::run(args),
            Command::Parity(args) => parity::run(args),
            Command::Predict(args) => predict::run(args).map(|_| ()),
            Command::Serve(args) => serve::run(args),
            Command::Eval(args) => eval::run(args),
        }
    }
}
