//! The learner's algorithms: GAE and the PPO batch of a rollout, PPO with clipped surrogate and
//! value losses, the adaptive learning rate, an Adam whose state can be checkpointed, the
//! assembly of bus chunks into one rollout, and the admission rules that decide which chunks
//! make an iteration, and the learner service that runs them on the bus (`service`) with its
//! metrics lines (`metrics`). The rollout's layout itself is the `rollout` crate's, shared with actors.
//!
//! This crate links candle (through `policy`) but never calls the simulator: it sees observations,
//! actions and rewards as plain arrays.

pub mod adam;
pub mod admission;
pub mod batch;
pub mod gae;
pub mod ingest;
pub mod metrics;
pub mod ppo;
pub mod service;
pub mod slots;
pub mod trainer;

pub use adam::{Adam, AdamParams};
pub use admission::{AdmissionRules, Event, IterationGate, Step};
pub use batch::to_batch;
pub use ppo::{
    GradientFlow, PpoBatch, PpoConfig, UpdateStats, adapt_lr, gradient_flow, ppo_loss, ppo_update, shard_minibatch,
    sharded_gradients,
};
pub use trainer::{Trainer, TrainerSetup, UpdateReport, checkpoint_iteration, checkpoint_stem_of, latest_checkpoint};
