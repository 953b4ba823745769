//! The real model behind the server: [`PolicyServer`] maps an openpi observation onto a
//! [`PolicyInput`] with an [`ObsMapping`], runs [`Policy::infer`] and returns its
//! de-normalised action chunk `[H, A]`.

use std::time::Instant;

use super::mapping::ObsMapping;
use super::{BoxError, Observation, Response, ServePolicy};
use crate::policy::{Policy, PolicyInput};

/// A loaded [`Policy`] served over the openpi protocol.
pub struct PolicyServer {
    policy: Policy,
    mapping: ObsMapping,
    seed: u64,
    checkpoint: String,
}

impl PolicyServer {
    /// Serve `policy` with `mapping` (checked against the policy's cameras), sampling every
    /// request from the same noise `seed` so that answers are a pure function of the observation.
    pub fn new(
        policy: Policy,
        mapping: ObsMapping,
        seed: u64,
        checkpoint: String,
    ) -> Result<Self, super::MappingError> {
        mapping.validate(policy.cameras())?;
        Ok(PolicyServer {
            policy,
            mapping,
            seed,
            checkpoint,
        })
    }

    /// The mapping in use.
    pub fn mapping(&self) -> &ObsMapping {
        &self.mapping
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
}

impl ServePolicy for PolicyServer {
    fn metadata(&self) -> serde_json::Value {
        let mut meta = serde_json::json!({
            "server": "robust-wam",
            "version": env!("CARGO_PKG_VERSION"),
            "checkpoint": self.checkpoint,
            "image_keys": self.policy.cameras().iter()
                .map(|c| self.mapping.images[c].clone()).collect::<Vec<_>>(),
            "state_keys": self.mapping.state,
            "prompt_key": self.mapping.prompt,
            "seed": self.seed,
        });
        let m = meta.as_object_mut().expect("a JSON object");
        if let serde_json::Value::Object(p) = self.policy.metadata() {
            if let Some(f) = p.get("family") {
                m.insert("model".into(), f.clone());
            }
            for (k, v) in p {
                m.entry(k).or_insert(v);
            }
        }
        meta
    }

    fn infer(&self, obs: &Observation) -> Result<Response, BoxError> {
        let mapped = self.mapping.extract(obs, self.policy.state_dim())?;
        let t = Instant::now();
        let out = self.policy.infer(&PolicyInput {
            images: mapped.images,
            state: mapped.state,
            prompt: mapped.prompt,
            seed: self.seed,
        })?;
        let infer_ms = t.elapsed().as_secs_f64() * 1e3;
        Ok(Response {
            actions: out.actions,
            horizon: out.horizon,
            action_dim: out.action_dim,
            policy_timing: [("infer_ms".to_string(), infer_ms)].into(),
        })
    }
}
