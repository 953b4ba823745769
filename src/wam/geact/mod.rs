//! GE-Act (AgibotTech/Genie-Envisioner at commit 7e007c7, "GE-Act": the LTX-Video 2B
//! multi-view video DiT plus a 160 M action expert of the same depth whose layer ℓ
//! cross-attends to video layer ℓ), specified in shared/geact/ARCHITECTURE.md.
//!
//! - [`config`]: the DiT's diffusers `config.json` plus the action-expert settings, the key list.
//! - [`tables`]: the float32 RoPE and timestep tables, bit-exact to the reference's.
//! - [`checkpoint`]: the diffusers directory format, strict keys, export back to it.
//! - [`fixture`]: the reference's fixture cases, run by `robust-wam parity`.
//! - [`model`]: the video blocks, the action expert, the joint forward and the video cache.
//! - [`vae`]: the LTX-Video VAE encoder that turns memory frames and the future clip into the
//!   DiT's normalised latents (§10).
//! - [`wam`]: the recipe config, the action training step, the sampler, the
//!   [`crate::wam::WorldActionModel`] impl (Robust-WAM's queries as §15 places them).

pub mod checkpoint;
pub mod config;
pub mod data;
pub mod fixture;
pub mod model;
pub mod policy;
pub mod tables;
pub mod train;
pub mod vae;
pub mod wam;

pub use config::GeActDitConfig;
pub use model::{ActionInputs, ActionOutput, ExtraTokens, GeActDit, VideoCache, VideoInputs};
pub use wam::{GeAct, GeActBatch, GeActConfig, GeActDraws, GeActObservation};
