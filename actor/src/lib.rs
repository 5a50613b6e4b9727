//! Acting with a policy on a batch of G1 envs: building the model's inputs exactly as the
//! update rebuilds them ([`agent`]), collecting rollouts ([`collect`]), and encoding them as
//! trajectory chunks for the bus ([`chunk`]). The actor service (in the `dynamite` binary) and
//! the single-process trainer both run [`Collector`]; evaluation and rendering use
//! [`CheckpointDriver`].

pub mod agent;
pub mod chunk;
pub mod collect;

pub use agent::{CheckpointDriver, act, obs_input, values};
pub use collect::{Collector, Rollout, TimeoutRecord, action_rng};

/// The observation layout names, as stored in checkpoints.
pub fn obs_layout() -> Vec<String> {
    sim::obs::OBS_LAYOUT.iter().map(|(n, _)| n.to_string()).collect()
}
