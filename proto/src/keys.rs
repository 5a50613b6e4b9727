//! Key expressions, all under `dynamite/<run>/`, built in this one place.
//!
//! | key | message | direction |
//! | --- | --- | --- |
//! | `dynamite/<run>/spec` | `RunSpec` (queryable) | learner → actors, evaluator |
//! | `dynamite/<run>/traj/<actor>` | `TrajectoryChunk` | actor → learner |
//! | `dynamite/<run>/weights` | `Weights` | learner → actors |
//! | `dynamite/<run>/weights/latest` | `Weights` (queryable) | learner → late actors |
//! | `dynamite/<run>/heartbeat/<actor>` | `Heartbeat` | actor → learner, watch |
//! | `dynamite/<run>/metrics/<source>` | `Metrics` | any → watch, up |
//! | `dynamite/<run>/ckpt` | `CheckpointAnnounce` | learner → evaluator |
//! | `dynamite/<run>/ckpt/<version>` | `CheckpointBytes` (queryable) | learner → evaluator |
//! | `dynamite/<run>/control` | `RunControl` | learner → everyone |
//! | `dynamite/<run>/join/<instance>` | `JoinRequest` → `JoinReply` (queryable) | actor → learner |

/// The key expressions of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

/// Whether `s` may be used as a run or actor id: a non-empty key-expression chunk without
/// wildcards or separators.
pub fn valid_id(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 64
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.')
}

impl Keys {
    /// Keys of run `run_id` (checked with [`valid_id`]).
    pub fn new(run_id: &str) -> Result<Self, String> {
        if !valid_id(run_id) {
            return Err(format!(
                "run id {run_id:?}: use 1-64 ASCII letters, digits, '-', '_' or '.'"
            ));
        }
        Ok(Self {
            root: format!("dynamite/{run_id}"),
        })
    }

    /// The run's resolved configuration (queryable).
    pub fn spec(&self) -> String {
        format!("{}/spec", self.root)
    }
    /// One actor's trajectory chunks.
    pub fn traj(&self, actor: &str) -> String {
        format!("{}/traj/{actor}", self.root)
    }
    /// Every actor's trajectory chunks.
    pub fn traj_all(&self) -> String {
        format!("{}/traj/*", self.root)
    }
    /// Weights broadcast.
    pub fn weights(&self) -> String {
        format!("{}/weights", self.root)
    }
    /// The latest weights (queryable).
    pub fn weights_latest(&self) -> String {
        format!("{}/weights/latest", self.root)
    }
    /// One actor's heartbeats.
    pub fn heartbeat(&self, actor: &str) -> String {
        format!("{}/heartbeat/{actor}", self.root)
    }
    /// Every actor's heartbeats.
    pub fn heartbeat_all(&self) -> String {
        format!("{}/heartbeat/*", self.root)
    }
    /// Metrics of one source.
    pub fn metrics(&self, source: &str) -> String {
        format!("{}/metrics/{source}", self.root)
    }
    /// Metrics of every source.
    pub fn metrics_all(&self) -> String {
        format!("{}/metrics/*", self.root)
    }
    /// Checkpoint announcements.
    pub fn ckpt_announce(&self) -> String {
        format!("{}/ckpt", self.root)
    }
    /// The bytes of checkpoint `version` (queryable).
    pub fn ckpt_bytes(&self, version: u64) -> String {
        format!("{}/ckpt/{version}", self.root)
    }
    /// Every checkpoint's bytes (the learner's queryable).
    pub fn ckpt_bytes_all(&self) -> String {
        format!("{}/ckpt/*", self.root)
    }
    /// Run control (finish notices).
    pub fn control(&self) -> String {
        format!("{}/control", self.root)
    }
    /// The join query of the actor process with token `instance`.
    pub fn join(&self, instance: u64) -> String {
        format!("{}/join/{instance:016x}", self.root)
    }
    /// Every join query (the learner's queryable).
    pub fn join_all(&self) -> String {
        format!("{}/join/*", self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_under_the_run() {
        let k = Keys::new("exp-1").expect("valid");
        assert_eq!(k.traj("a0"), "dynamite/exp-1/traj/a0");
        assert_eq!(k.weights_latest(), "dynamite/exp-1/weights/latest");
        assert_eq!(k.ckpt_bytes(12), "dynamite/exp-1/ckpt/12");
    }

    #[test]
    fn ids_with_wildcards_are_refused() {
        for bad in ["", "a/b", "*", "**", "a$b", "a b"] {
            assert!(Keys::new(bad).is_err(), "{bad:?}");
        }
    }
}
