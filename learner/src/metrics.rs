//! One iteration's metrics line (`metrics.jsonl`, and the `Metrics` message on the bus): the
//! episodes that ended, the update's losses and timings, the counters. Written by
//! `dynamite train` and the learner service alike.

use serde_json::json;

use crate::{Trainer, UpdateReport};

/// Episode statistics of one iteration.
#[derive(Debug, Default)]
pub struct EpisodeAgg {
    n: usize,
    ret: f64,
    len: f64,
    timeouts: usize,
    diverged: usize,
    track_xy: f64,
    track_n: usize,
    terms: std::collections::BTreeMap<String, f64>,
}

impl EpisodeAgg {
    /// Adds one episode from its parts (as carried in trajectory chunks).
    pub fn add_parts<'a>(
        &mut self,
        total_reward: f32,
        length: u32,
        terminated: bool,
        diverged: bool,
        tracking_error_xy: f32,
        terms: impl Iterator<Item = (&'a str, f32)>,
    ) {
        self.n += 1;
        self.ret += total_reward as f64;
        self.len += length as f64;
        self.timeouts += usize::from(!terminated);
        self.diverged += usize::from(diverged);
        if tracking_error_xy.is_finite() {
            self.track_xy += tracking_error_xy as f64;
            self.track_n += 1;
        }
        for (name, v) in terms {
            *self.terms.entry(name.to_string()).or_default() += v as f64;
        }
    }

    /// Mean length in control steps of the episodes added (None when none ended).
    pub fn mean_length(&self) -> Option<f32> {
        (self.n > 0).then(|| (self.len / self.n as f64) as f32)
    }

    /// Mean tracking error of the episodes long enough to measure it (None when there are none).
    pub fn mean_tracking_error(&self) -> Option<f32> {
        (self.track_n > 0).then(|| (self.track_xy / self.track_n as f64) as f32)
    }

    /// The randomization curriculum's scale after an iteration at `scale` with these episodes
    /// (`dynamite train` and the learner service widen it by the same rule).
    pub fn next_randomization_scale(&self, cfg: &spec::RunConfig, scale: f32) -> f32 {
        let sim = &cfg.sim;
        sim.task.randomization_curriculum.next_scale(
            scale,
            self.mean_length().map(|l| l / sim.episode_steps() as f32),
            self.mean_tracking_error(),
        )
    }

    /// Means over the episodes added (nulls when none ended).
    pub fn to_json(&self) -> serde_json::Value {
        let n = self.n.max(1) as f64;
        let terms: serde_json::Map<String, serde_json::Value> =
            self.terms.iter().map(|(k, v)| (k.clone(), json!(v / n))).collect();
        json!({
            "episodes": self.n,
            "return": if self.n > 0 { json!(self.ret / n) } else { json!(null) },
            "length": if self.n > 0 { json!(self.len / n) } else { json!(null) },
            "timeout_fraction": if self.n > 0 { json!(self.timeouts as f64 / n) } else { json!(null) },
            "diverged": self.diverged,
            "tracking_error_xy": if self.track_n > 0 { json!(self.track_xy / self.track_n as f64) } else { json!(null) },
            "terms": terms,
        })
    }
}

/// The metrics line of one iteration.
pub fn metrics_line(
    trainer: &Trainer,
    report: &UpdateReport,
    episodes: &EpisodeAgg,
    timing: (f64, f64, f64),
    wall_s: f64,
    diverged_total: u64,
    build: &str,
) -> serde_json::Value {
    let (t_sim, t_inf, t_iter) = timing;
    json!({
        "iteration": trainer.iteration(), "env_steps": trainer.env_steps(), "wall_s": wall_s,
        "build": build,
        "env_steps_per_s": report.env_steps as f64 / t_iter.max(1e-9), "batch_env_steps": report.env_steps,
        "time_sim_s": t_sim, "time_inference_s": t_inf, "time_update_s": report.seconds,
        "episode": episodes.to_json(), "loss": report.stats, "aux_targets": spec::FACTOR_TARGETS,
        "gradient_flow": report.gradient_flow, "action_std": report.action_std,
        "diverged_total": diverged_total,
    })
}
