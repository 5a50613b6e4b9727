//! The learner's algorithms: rollout storage, GAE, PPO with clipped surrogate and value losses,
//! the adaptive learning rate, and an Adam whose state can be checkpointed.
//!
//! This crate links candle (through `policy`) but never the simulator: it sees observations,
//! actions and rewards as plain arrays.

pub mod adam;
pub mod gae;
pub mod history;
pub mod ingest;
pub mod ppo;
pub mod storage;
pub mod trainer;

pub use adam::{Adam, AdamParams};
pub use ppo::{
    GradientFlow, PpoBatch, PpoConfig, UpdateStats, adapt_lr, gradient_flow, ppo_loss, ppo_update, shard_minibatch,
    sharded_gradients,
};
pub use storage::{HistoryStore, RecurrentStore, RolloutStorage, history_input};
pub use trainer::{Trainer, TrainerSetup, UpdateReport, latest_checkpoint};
