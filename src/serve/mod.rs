//! `robust-wam serve`: a policy server that speaks openpi's websocket protocol, so the stock
//! `openpi-client` (openpi's LIBERO, ALOHA, DROID examples, LIBERO-Plus, RoboTwin forks) can
//! drive a Robust-WAM checkpoint. The protocol is specified in shared/serving/OPENPI_PROTOCOL.md;
//! docs/serve.md says how to use it.
//!
//! - [`adapter`]: the real model behind the server ([`adapter::PolicyServer`]).
//! - [`codec`]: msgpack frames with openpi's numpy marker maps ([`NdArray`], [`Item`]).
//! - [`mapping`]: which observation keys feed which camera, the state and the prompt.
//! - [`server`]: the WebSocket server ([`Server`]), generic over a [`ServePolicy`].
//!
//! Session, as openpi's: the server sends one binary metadata frame first, then answers each
//! binary observation frame with one binary response frame; a request it cannot serve gets a
//! text frame with the reason and a close with code 1011. There is no reset message, so a
//! policy should be a pure function of the observation.

pub mod adapter;
pub mod codec;
pub mod mapping;
pub mod server;

pub use codec::{CodecError, DType, Item, NdArray, Observation};
pub use mapping::{MappedObs, MappingError, ObsMapping};
pub use server::{ServeConfig, ServeError, Server, ShutdownHandle};

use std::collections::BTreeMap;

/// The error a policy returns for a request it cannot serve; its text (with its `source()`
/// chain) goes to the client in the error frame, so it should say how to fix the request.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// One answer: an action chunk in the environment's own action space.
#[derive(Debug, Clone, PartialEq)]
pub struct Response {
    /// `[horizon, action_dim]` row-major, denormalised.
    pub actions: Vec<f32>,
    /// H: rows of the chunk.
    pub horizon: usize,
    /// A: values per action.
    pub action_dim: usize,
    /// The policy's own timings in ms (sent as `policy_timing`; `infer_ms` is added if absent).
    pub policy_timing: BTreeMap<String, f64>,
}

/// What the server serves. It runs on the server's single model thread (requests from all
/// connections are served one at a time, in arrival order), so it needs neither `Send` nor
/// `Sync`; it should not keep state between calls (the protocol has no reset).
pub trait ServePolicy {
    /// The metadata map sent as the first frame of every connection (plain JSON-like values).
    fn metadata(&self) -> serde_json::Value;

    /// Answer one observation (the decoded top-level map of a request frame).
    fn infer(&self, obs: &Observation) -> Result<Response, BoxError>;
}
