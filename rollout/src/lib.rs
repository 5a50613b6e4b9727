//! The rollout contract, owned by neither side of it: what an actor stores while it acts and
//! what the learner updates on.
//!
//! - [`history`]: token streams and the window function that builds a history model's input,
//!   at act time from the live stream and at update time from the stored chunk.
//! - [`storage`]: one iteration's samples ([`RolloutStorage`]) and the model inputs rebuilt from
//!   them ([`RolloutStorage::inputs`]) exactly as they were at act time.
//! - [`weights`]: a policy as a `Weights` message and back, the one place a model travels as
//!   bytes (the learner sends, actors and the evaluator rebuild).
//!
//! It links candle (through `policy`) and the wire types, never the simulator or the optimizer.

pub mod history;
pub mod storage;
pub mod weights;

pub use history::{TokenStream, window};
pub use storage::{HistoryStore, RecurrentStore, RolloutStorage, history_input};
pub use weights::{CollectWith, ReceivedPolicy, policy_from_checkpoint, policy_from_weights, unix_ns, weights_message};
