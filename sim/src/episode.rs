//! What an env step and an episode report: end reasons, episode summaries, step outcomes,
//! scheduled evaluation pushes, and the per-episode accumulators behind the summaries.

use serde::Serialize;

use crate::dynamics::DynamicsParams;
use crate::obs::OBS_DIM;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The time limit (a truncation: bootstrap from the final observation).
    TimeLimit,
    /// A forbidden part touched the ground.
    BodyContact,
    /// The pelvis went too low.
    BaseHeight,
    /// Roll or pitch beyond the limit.
    Orientation,
    /// Non-finite or exploding state: terminal with the termination penalty, like a fall (never
    /// bootstrapped), and counted apart.
    Diverged,
}

impl EndReason {
    /// Whether this ending is a termination (no bootstrap) rather than a truncation.
    pub fn is_termination(self) -> bool {
        self != Self::TimeLimit
    }
}

/// Summary of a finished episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeSummary {
    /// Control steps.
    pub length: u32,
    /// Why it ended.
    pub reason: EndReason,
    /// Sum of weighted rewards.
    pub total_reward: f32,
    /// Weighted episode sum of each active term.
    pub terms: Vec<(String, f32)>,
    /// Mean |v_xy - cmd_xy| (yaw frame, true state) over steps at t >= 2 s; NaN if none.
    pub tracking_error_xy: f32,
    /// Mean |w_z - cmd_wz| over steps at t >= 2 s; NaN if none.
    pub tracking_error_yaw: f32,
    /// Horizontal distance from the spawn point, m.
    pub distance_m: f32,
    /// The dynamics the episode ran with.
    pub dynamics: DynamicsParams,
}

/// What one control step produced.
#[derive(Debug, Clone)]
pub struct StepOutcome {
    /// Weighted reward of the step.
    pub reward: f32,
    /// The episode ended in a termination.
    pub terminated: bool,
    /// The episode hit its time limit.
    pub truncated: bool,
    /// On episode end, the observation of the final state (before the reset).
    pub final_obs: Option<[f32; OBS_DIM]>,
    /// On episode end, its summary.
    pub episode: Option<EpisodeSummary>,
}

/// A scheduled push for evaluation: exact Δv (world frame) at a control step of the episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PushEvent {
    /// Episode control step at which it is applied.
    pub step: u32,
    /// Horizontal velocity change, m/s.
    pub dv: [f32; 2],
}

/// Per-episode accumulators.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
pub(crate) struct EpisodeStats {
    pub(crate) total: f32,
    pub(crate) terms: Vec<f32>,
    pub(crate) track_xy_sum: f32,
    pub(crate) track_yaw_sum: f32,
    pub(crate) track_n: u32,
}
