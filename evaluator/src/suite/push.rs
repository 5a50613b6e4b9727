//! Push recovery: one push of exact magnitude after walking, falls counted as failures (the
//! primary endpoint). Recovered means back within the episode's own pre-push tracking error plus
//! a margin, held for a while, within a deadline after the push: an absolute threshold would
//! make a policy that tracks poorly before the push unable ever to "recover".

use actor::CheckpointDriver;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use sim::dynamics::DynamicsPins;
use sim::{PushEvent, SimConfig};

use super::round6;
use super::sweeps::{pushes_for, run_episodes};

/// Push-recovery settings.
#[derive(Debug, Clone, Copy)]
pub struct PushProtocol {
    /// Walking time before the push, s.
    pub settle_s: f32,
    /// The pre-push tracking baseline is the mean error over this long before the push, s.
    pub baseline_s: f32,
    /// Recovered: the error back within baseline + `margin`, m/s...
    pub margin: f32,
    /// ... held this long, s ...
    pub hold_s: f32,
    /// ... starting at most this long after the push, s. Falls count over the whole window
    /// (`return_within_s + hold_s`).
    pub return_within_s: f32,
}

impl Default for PushProtocol {
    fn default() -> Self {
        Self {
            settle_s: 3.0,
            baseline_s: 1.0,
            margin: 0.1,
            hold_s: 1.0,
            return_within_s: 3.0,
        }
    }
}

impl PushProtocol {
    /// Length of the observed window after the push, s.
    pub fn window_s(&self) -> f32 {
        self.return_within_s + self.hold_s
    }
}

/// Per-env outcome of one push.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PushOutcome {
    /// Fell inside the window (a failure).
    pub fell: bool,
    /// Seconds from the push to the start of the first hold period within the threshold.
    pub recovery_s: Option<f32>,
    /// Largest tracking error in the window, m/s.
    pub peak_error: f32,
    /// Sum of rewards in the window.
    pub post_push_return: f32,
    /// The episode's own threshold: pre-push mean error + margin, m/s.
    pub threshold: f32,
}

/// How `score_push` judges a trace, in control steps.
#[derive(Debug, Clone, Copy)]
pub struct RecoveryRule {
    /// Margin over the pre-push error, m/s.
    pub margin: f32,
    /// Steps the error must stay within the threshold.
    pub hold: usize,
    /// Latest step after the push at which the hold period may start.
    pub latest_start: usize,
    /// Control period, s.
    pub dt: f32,
}

/// Scores one env's post-push trace: its pre-push errors (the baseline), the tracking errors of
/// the window steps it stood through, the rewards of every window step (the fall step included),
/// and whether it fell in the window. A fall is a failure whatever the error did before it.
pub fn score_push(pre: &[f32], errors: &[f32], rewards: &[f32], fell: bool, rule: RecoveryRule) -> PushOutcome {
    let peak_error = errors.iter().copied().fold(0.0, f32::max);
    let post_push_return = rewards.iter().sum();
    let baseline = if pre.is_empty() {
        0.0
    } else {
        pre.iter().sum::<f32>() / pre.len() as f32
    };
    let threshold = baseline + rule.margin;
    let mut outcome = PushOutcome {
        fell,
        recovery_s: None,
        peak_error,
        post_push_return,
        threshold,
    };
    if fell {
        return outcome;
    }
    let mut run = 0;
    for (k, e) in errors.iter().enumerate() {
        run = if *e <= threshold { run + 1 } else { 0 };
        if run >= rule.hold {
            let start = k + 1 - rule.hold;
            if start <= rule.latest_start {
                outcome.recovery_s = Some(start as f32 * rule.dt);
            }
            break;
        }
    }
    outcome
}

/// Push recovery's results (`suite.json`'s `push_recovery`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PushRecovery {
    /// The protocol the rows were measured with.
    pub protocol: ProtocolReport,
    /// One row per push magnitude.
    pub magnitudes: Vec<MagnitudeRow>,
}

/// [`PushProtocol`] as recorded in a result, seconds and m/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProtocolReport {
    /// Walking time before the push.
    pub settle_s: f64,
    /// Observed window after the push.
    pub window_s: f64,
    /// Length of the pre-push tracking baseline.
    pub baseline_s: f64,
    /// Margin over the baseline.
    pub margin_m_s: f64,
    /// Hold period.
    pub hold_s: f64,
    /// Latest start of the hold period after the push.
    pub return_within_s: f64,
}

/// One push magnitude's outcomes. The rates are over the pushed episodes only, and `None`
/// when none was pushed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MagnitudeRow {
    /// Push magnitude, m/s.
    pub magnitude: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes still standing at the push.
    pub pushed: usize,
    /// Episodes that fell before the push (not pushed).
    pub fell_before_push: usize,
    /// Share of the pushed episodes that fell in the window.
    pub fall_rate: Option<f64>,
    /// Share of the pushed episodes that recovered.
    pub recovery_rate: Option<f64>,
    /// Mean recovery time of the recovered, s.
    pub mean_recovery_s: Option<f64>,
    /// Mean peak tracking error in the window, m/s.
    pub mean_peak_error: Option<f64>,
    /// Mean return over the window.
    pub mean_post_push_return: Option<f64>,
    /// Mean recovery threshold (pre-push error + margin), m/s.
    pub mean_threshold: Option<f64>,
}

/// One magnitude's row: the rates are over the pushed episodes only, and null when none was
/// pushed (every episode fell before the push): a policy that never stood has no recovery rate,
/// not a rate of 0.
pub fn magnitude_summary(
    magnitude: f32,
    episodes: usize,
    fell_before_push: usize,
    outcomes: &[PushOutcome],
) -> MagnitudeRow {
    let mean = |values: Vec<f64>| -> Option<f64> {
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    };
    let share = |hits: usize| -> Option<f64> { (!outcomes.is_empty()).then(|| hits as f64 / outcomes.len() as f64) };
    let recovered: Vec<f64> = outcomes.iter().filter_map(|o| o.recovery_s.map(f64::from)).collect();
    MagnitudeRow {
        magnitude: f64::from(magnitude),
        episodes,
        pushed: outcomes.len(),
        fell_before_push,
        fall_rate: share(outcomes.iter().filter(|o| o.fell).count()),
        recovery_rate: share(recovered.len()),
        mean_recovery_s: mean(recovered),
        mean_peak_error: mean(outcomes.iter().map(|o| o.peak_error as f64).collect()),
        mean_post_push_return: mean(outcomes.iter().map(|o| o.post_push_return as f64).collect()),
        mean_threshold: mean(outcomes.iter().map(|o| o.threshold as f64).collect()),
    }
}

/// Runs push recovery at each magnitude.
pub fn run_push_recovery(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    magnitudes: &[f32],
    episodes: usize,
    seed: u64,
    threads: usize,
    protocol: PushProtocol,
) -> anyhow::Result<PushRecovery> {
    let dt = cfg.control_dt_s();
    let push_step = (protocol.settle_s / dt).round() as u32;
    let baseline_steps = (protocol.baseline_s / dt).round() as u32;
    let window = (protocol.window_s() / dt).round() as usize;
    let rule = RecoveryRule {
        margin: protocol.margin,
        hold: (protocol.hold_s / dt).round() as usize,
        latest_start: (protocol.return_within_s / dt).round() as usize,
        dt,
    };
    let mut out = Vec::new();
    for (mi, &m) in magnitudes.iter().enumerate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ((mi as u64 + 101) << 32));
        let pushes: Vec<Vec<PushEvent>> = (0..episodes)
            .map(|_| pushes_for(&mut rng, &[push_step], (m, m)))
            .collect();
        let mut pre = vec![Vec::with_capacity(baseline_steps as usize); episodes];
        let mut errors = vec![Vec::with_capacity(window); episodes];
        let mut rewards = vec![Vec::with_capacity(window); episodes];
        let mut fell = vec![false; episodes];
        let mut fell_before = vec![false; episodes];
        // The episode step each env is at (an env that just ended has already been reset).
        let mut at = vec![0u32; episodes];
        run_episodes(
            driver,
            cfg,
            DynamicsPins::default(),
            pushes,
            seed,
            threads,
            |venv, step, finished| {
                for i in 0..episodes {
                    if finished[i] || fell[i] || fell_before[i] {
                        continue;
                    }
                    at[i] += 1;
                    let in_window = at[i] > push_step && (at[i] as usize) <= push_step as usize + window;
                    if step.terminated[i] {
                        if in_window {
                            fell[i] = true;
                            rewards[i].push(step.rewards[i]);
                        } else if at[i] <= push_step {
                            fell_before[i] = true;
                        }
                    } else if in_window {
                        errors[i].push(venv.envs()[i].tracking_error_xy());
                        rewards[i].push(step.rewards[i]);
                    } else if at[i] <= push_step && at[i] + baseline_steps > push_step {
                        pre[i].push(venv.envs()[i].tracking_error_xy());
                    }
                }
            },
        )?;
        let outcomes: Vec<PushOutcome> = (0..episodes)
            .filter(|&i| !fell_before[i])
            .map(|i| score_push(&pre[i], &errors[i], &rewards[i], fell[i], rule))
            .collect();
        let fell_before_push = fell_before.iter().filter(|f| **f).count();
        out.push(magnitude_summary(m, episodes, fell_before_push, &outcomes));
    }
    Ok(PushRecovery {
        protocol: ProtocolReport {
            settle_s: round6(protocol.settle_s),
            window_s: round6(protocol.window_s()),
            baseline_s: round6(protocol.baseline_s),
            margin_m_s: round6(protocol.margin),
            hold_s: round6(protocol.hold_s),
            return_within_s: round6(protocol.return_within_s),
        },
        magnitudes: out,
    })
}
