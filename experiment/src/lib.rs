//! Experiments that compose the roles in one process, with no bus:
//!
//! - [`train`]: single-process PPO, the actor's [`actor::Collector`] and the learner's
//!   [`learner::Trainer`] in one loop, with exact resume (`dynamite train`);
//! - [`study`]: a grid of models x seeds x tasks, each trained, then evaluated by the
//!   evaluator's protocols, and the study report over them (`dynamite study`).
//!
//! The distributed composition of the same roles (router, learner, actor and evaluator
//! processes) is `dynamite up`, in the binary.

pub mod study;
pub mod train;
