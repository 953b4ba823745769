//! Training: the optimiser with savable state and its schedule ([`optim`]), the run directory
//! and checkpoints ([`run`]), the loop ([`trainer`]) and the loss-curve plot ([`plot`]).

pub mod compat;
pub mod config;
pub mod data;
pub mod family;
pub mod optim;
pub mod plot;
pub mod prefetch;
pub mod run;
pub mod tensorboard;
pub mod trainer;

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A tensor operation failed.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    /// The WAM family failed.
    #[error(transparent)]
    Wam(#[from] crate::wam::WamError),
    /// The Robust-WAM stage failed.
    #[error(transparent)]
    Robust(#[from] crate::robust::RobustError),
    /// The optimiser failed.
    #[error(transparent)]
    Optim(#[from] optim::OptimError),
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The run directory exists and neither resume nor overwrite was asked for.
    #[error(
        "output directory {0} already exists and is not empty. Pass --resume to continue it, \
         --overwrite to start it again, or choose another output_dir"
    )]
    Exists(String),
    /// `--resume` without a checkpoint.
    #[error(
        "cannot resume: {0} does not exist (no checkpoint was saved yet); start without --resume"
    )]
    NoCheckpoint(String),
    /// A checkpoint does not fit the run.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A loss or the gradient norm is NaN / infinite.
    #[error("non-finite value at step {step} (micro-batch {micro}): {components}; the run stopped before updating the weights; {saved}")]
    NonFinite {
        /// 1-indexed step.
        step: u64,
        /// Micro-batch within the step.
        micro: u64,
        /// Every loss component with its value.
        components: String,
        /// What is on disk (the last checkpoint, or that none was saved).
        saved: String,
    },
    /// The update of a step made weights or optimiser moments NaN / infinite (a diverging
    /// learning rate): nothing of that step is saved.
    #[error("the update of step {step} made {tensors} non-finite (lr {lr:e}): the run diverged; it stopped without saving step {step}; {saved}. Lower optim.lr (or its warm-up, optim.warmup_ratio) and start again")]
    NonFiniteWeights {
        /// 1-indexed step.
        step: u64,
        /// How many tensors, and some names.
        tensors: String,
        /// The learning rate of the step.
        lr: f64,
        /// What is on disk (the last checkpoint, or that none was saved).
        saved: String,
    },
    /// The data pipeline failed.
    #[error("data: {0}")]
    Data(String),
}
