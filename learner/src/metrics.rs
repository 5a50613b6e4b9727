//! One iteration's metrics line (`metrics.jsonl`, and the `Metrics` message on the bus): the
//! episodes that ended, the update's losses and timings, the counters. Written by
//! `dynamite train` and the learner service alike.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ppo::{GradientFlow, UpdateStats};
use crate::{Trainer, UpdateReport};

/// Before a resume from the checkpoint of iteration `first_iteration - 1`: the metrics lines of
/// that iteration and later belong to a run that went past the checkpoint and was stopped, and
/// the resumed run recomputes them. They move from `metrics.jsonl` (rewritten atomically) to the
/// end of `metrics.superseded.jsonl`, so the curve has each iteration once and nothing is lost.
pub fn set_aside_metrics_after(path: &Path, first_iteration: u64) -> anyhow::Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let (keep, superseded): (Vec<&str>, Vec<&str>) = text.lines().filter(|l| !l.trim().is_empty()).partition(|l| {
        serde_json::from_str::<serde_json::Value>(l)
            .ok()
            .and_then(|v| v["iteration"].as_u64())
            .is_none_or(|it| it < first_iteration)
    });
    if superseded.is_empty() {
        return Ok(());
    }
    let mut aside = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path.with_file_name("metrics.superseded.jsonl"))?;
    for line in &superseded {
        writeln!(aside, "{line}")?;
    }
    aside.sync_all()?;
    let kept: String = keep.iter().map(|l| format!("{l}\n")).collect();
    crate::trainer::write_atomic(path, kept.as_bytes())?;
    Ok(())
}

/// One iteration's metrics (a line of `metrics.jsonl`). Fields a line of an older build lacks
/// read as their defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct IterationMetrics {
    /// PPO iteration.
    pub iteration: u64,
    /// Env steps trained on so far.
    pub env_steps: u64,
    /// Wall time since the process started training, s.
    pub wall_s: f64,
    /// The build that ran the iteration (commit, `-dirty` with local changes).
    pub build: String,
    /// Env steps of the iteration per second of its wall time.
    pub env_steps_per_s: f64,
    /// Env steps in the update's batch.
    pub batch_env_steps: u64,
    /// Simulation time of the iteration, s.
    pub time_sim_s: f64,
    /// Policy inference time while collecting, s.
    pub time_inference_s: f64,
    /// Update time, s.
    pub time_update_s: f64,
    /// The episodes that ended.
    pub episode: EpisodeStats,
    /// The update's losses.
    pub loss: UpdateStats,
    /// Names of the aux-loss targets (the order of `loss.aux_per_target`).
    pub aux_targets: Vec<String>,
    /// Gradient-flow diagnostics (on the iterations they are due).
    pub gradient_flow: Vec<GradientFlow>,
    /// Mean action standard deviation after the update.
    pub action_std: f32,
    /// Diverged physics states so far.
    pub diverged_total: u64,
    /// The randomization curriculum's scale the iteration collected at.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub randomization_scale: Option<f32>,
    /// Whether the iteration collected with the task's late push regime (absent where the task
    /// has none).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub late_pushes: Option<bool>,
    /// Time the learner waited for chunks, s (the learner service).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub time_waiting_s: Option<f64>,
    /// What the learner decoded (the learner service).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ingest: Option<Ingest>,
    /// The actors and the bus counters (the learner service).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bus: Option<BusReport>,
}

/// Means over one iteration's ended episodes (`None` when none ended).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EpisodeStats {
    /// Episodes that ended.
    pub episodes: usize,
    /// Mean return.
    #[serde(rename = "return")]
    pub mean_return: Option<f64>,
    /// Mean length, control steps.
    pub length: Option<f64>,
    /// Fraction that reached the time limit.
    pub timeout_fraction: Option<f64>,
    /// Episodes whose physics diverged.
    pub diverged: usize,
    /// Mean tracking error of the episodes that measured it, m/s.
    pub tracking_error_xy: Option<f64>,
    /// Mean return per reward term.
    pub terms: BTreeMap<String, f64>,
}

/// Chunk decoding in one iteration of the learner service.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Ingest {
    /// Messages decoded.
    pub messages: u64,
    /// Their bytes.
    pub bytes: u64,
    /// Decode time, s.
    pub decode_s: f64,
    /// Decode throughput, MB/s (0 without decode time).
    pub mb_per_s: f64,
}

/// The actors as the learner sees them, and its bus counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BusReport {
    /// Actors whose chunks the iteration trained on.
    pub contributors: Vec<String>,
    /// Every actor heard from, by id.
    pub actors: BTreeMap<String, ActorReport>,
    /// Dropped and lost messages by kind.
    pub counters: BTreeMap<String, u64>,
    /// Actors not lost.
    pub actors_live: usize,
    /// Actor processes waiting for a slot of env columns (every slot held by a live actor).
    #[serde(default)]
    pub spares: usize,
    /// Slots given to a new actor after their holder fell silent, since the learner started.
    #[serde(default)]
    pub slot_takeovers: u64,
}

/// An actor's latest heartbeat.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorReport {
    /// Its envs.
    pub envs: u32,
    /// Its collection speed.
    pub env_steps_per_s: f64,
    /// The policy version it acts with.
    pub version: u64,
    /// Versions behind the learner.
    pub lag: u64,
    /// Lost (silent past the heartbeat timeout).
    pub lost: bool,
    /// Latency of its last weights, ms.
    pub weights_latency_ms: f64,
}

impl IterationMetrics {
    /// The line as written to `metrics.jsonl` and carried by the `Metrics` message.
    pub fn to_json(&self) -> serde_json::Value {
        spec::json::document(self)
    }
}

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

    /// Means over the episodes added (`None`s when none ended).
    pub fn stats(&self) -> EpisodeStats {
        let n = self.n.max(1) as f64;
        let ended = self.n > 0;
        EpisodeStats {
            episodes: self.n,
            mean_return: ended.then(|| self.ret / n),
            length: ended.then(|| self.len / n),
            timeout_fraction: ended.then(|| self.timeouts as f64 / n),
            diverged: self.diverged,
            tracking_error_xy: (self.track_n > 0).then(|| self.track_xy / self.track_n as f64),
            terms: self.terms.iter().map(|(k, v)| (k.clone(), v / n)).collect(),
        }
    }
}

/// The metrics of one iteration (the service-only parts left empty).
pub fn metrics_line(
    trainer: &Trainer,
    report: &UpdateReport,
    episodes: &EpisodeAgg,
    timing: (f64, f64, f64),
    wall_s: f64,
    diverged_total: u64,
    build: &str,
) -> IterationMetrics {
    let (t_sim, t_inf, t_iter) = timing;
    IterationMetrics {
        iteration: trainer.iteration(),
        env_steps: trainer.env_steps(),
        wall_s,
        build: build.into(),
        env_steps_per_s: report.env_steps as f64 / t_iter.max(1e-9),
        batch_env_steps: report.env_steps,
        time_sim_s: t_sim,
        time_inference_s: t_inf,
        time_update_s: report.seconds,
        episode: episodes.stats(),
        loss: report.stats.clone(),
        aux_targets: spec::FACTOR_TARGETS.iter().map(|t| t.to_string()).collect(),
        gradient_flow: report.gradient_flow.clone(),
        action_std: report.action_std,
        diverged_total,
        randomization_scale: None,
        late_pushes: None,
        time_waiting_s: None,
        ingest: None,
        bus: None,
    }
}
