//! The Unitree G1 in rapier3d, as a vectorized velocity-tracking environment.
//!
//! * `robot`: the project's own 12-joint G1 description and its validation;
//! * `world`: one robot in one rapier world: building it with the episode's dynamics, explicit
//!   PD actuation with armature, pushes, state and contact readout;
//! * `dynamics`: the five dynamics factors, their sampling, pinning and normalized targets;
//! * `terrain`: flat ground and heightfield tiles with a level curriculum;
//! * `obs`, `reward`: the 48-d observation and the reward terms;
//! * `env`: one env (commands, delay FIFO, pushes, terminations, resets);
//! * `episode`: what steps and episodes report (end reasons, summaries, outcomes);
//! * `vec_env`: N envs on a thread pool, deterministic for any thread count;
//! * `bounds`: the magnitudes an env of a configuration can produce (the learner's chunk check);
//! * `config`: the typed, validated configuration all of the above reads.
//!
//! This crate knows nothing about policies, tensors or the message bus.

pub mod bounds;
pub mod config;
pub mod dynamics;
pub mod env;
pub mod episode;
pub mod obs;
pub mod reward;
pub mod reward_term;
pub mod robot;
pub mod terrain;
pub mod vec_env;
pub mod world;

pub use config::{ConfigError, SimConfig};
pub use env::G1Env;
pub use episode::{EndReason, EpisodeSummary, PushEvent, StepOutcome};
pub use obs::{ACT_DIM, OBS_DIM};
pub use vec_env::{BatchStep, VecEnv};

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The robot description is malformed.
    #[error("robot description: {0}")]
    Robot(String),
    /// The configuration failed validation.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The thread pool could not be created.
    #[error("thread pool: {0}")]
    ThreadPool(String),
    /// A saved env state that cannot be restored.
    #[error("env state: {0}")]
    State(String),
}
