//! GE-Act (Genie-Envisioner's World-Action Model: the LTX-Video 2B DiT plus an action expert,
//! `github.com/AgibotTech/Genie-Envisioner` at `7e007c7`), ported from
//! `shared/geact/ARCHITECTURE.md`.
//!
//! - [`vae`]: the LTX-Video VAE encoder that turns memory frames and the future clip into the
//!   DiT's normalised latents (ARCHITECTURE §10).

pub mod vae;
