//! Acting with a policy on a batch of G1 envs: building the model's inputs exactly as the
//! update rebuilds them ([`agent`]), collecting rollouts ([`collect`]), and encoding them as
//! trajectory chunks for the bus ([`chunk`]), and the actor service that does it on the bus
//! ([`service`]). The actor service and the single-process trainer both run [`Collector`];
//! evaluation and rendering use [`CheckpointDriver`].

pub mod agent;
pub mod chunk;
pub mod collect;
pub mod service;

pub use agent::{CheckpointDriver, act, obs_input, values};
pub use collect::{Collector, Rollout, TimeoutRecord, action_rng};

/// The observation layout names, as stored in checkpoints.
pub fn obs_layout() -> Vec<String> {
    spec::obs_layout()
}
