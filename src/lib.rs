//! robust-wam: post-train video World-Action Models (WAMs) for robot manipulation with the
//! Robust-WAM method (semantic foresight queries aligned to a frozen DINOv3 teacher).
//!
//! Layout (one place per concept):
//! - [`hub`]: where weights come from (local directory, Hugging Face repo id, offline cache).
//! - [`teacher`]: the frozen DINOv3 ViT teacher and its exact preprocessing.
//! - [`data`]: the LeRobot dataset reader (v2.1 / v3.0 metadata, parquet, images, video).
//! - [`targets`]: the on-disk format of extracted teacher targets (shards + manifest).
//! - [`nn`]: small differentiable building blocks (norms, RoPE, attention, embeddings).
//! - [`wam`]: the WorldActionModel abstraction, flow matching, and one folder per family (FastWAM).
//! - [`text`]: FastWAM's umT5 text encoder, its tokenizer wrapper and text-embedding caches.
//! - [`robust`]: the Robust-WAM method (queries, τ map, alignment head and loss, ablations).
//! - [`train`]: the trainer, optimiser with savable state, schedule, run directory, metrics.
//! - [`policy`]: inference — an exported WAM as a policy (observation in, action chunk out).
//! - [`torch_pt`]: `torch.save` (`.pt` zip + pickle) archives, read and written without PyTorch.
//! - [`serve`]: the openpi websocket policy server behind `robust-wam serve`.
//! - [`eval`]: offline robustness evaluation (perturbation suites on held-out episodes).
//! - [`commands`]: one module per `robust-wam` subcommand.
//! - [`plot`]: bar and line charts as PNG files (plotters, embedded font).
//! - [`util`]: small shared helpers (atomic writes, hashing, progress).

pub mod commands;
pub mod data;
pub mod eval;
pub mod hub;
pub mod nn;
pub mod plot;
pub mod policy;
pub mod robust;
pub mod serve;
pub mod targets;
pub mod teacher;
pub mod text;
pub mod torch_pt;
pub mod train;
pub mod util;
pub mod wam;
