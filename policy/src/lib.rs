//! Policies in candle: the actor-critic models, the Gaussian action head, the observation
//! normalizer and checkpoint files.
//!
//! This crate knows nothing of the simulator or the bus: it maps observation tensors to action
//! distributions and values.

pub mod checkpoint;
pub mod gaussian;
pub mod lstm;
pub mod mlp;
pub mod model;
pub mod normalizer;
pub mod ops;
pub mod sharded;
pub mod transformer;

pub use model::{ActorCritic, HeadInput, LatentClamp, LatentKind, ModelKind, PolicyConfig, PolicyInput, PolicyOutput};
pub use normalizer::ObsNormalizer;
