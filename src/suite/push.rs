//! Push recovery: one push of exact magnitude after walking, falls counted as failures.

use actor::CheckpointDriver;
use rand::SeedableRng;
use serde_json::json;
use sim::dynamics::DynamicsPins;
use sim::{PushEvent, SimConfig};

use super::round6;
use super::sweeps::{pushes_for, run_episodes};

/// Push-recovery settings.
#[derive(Debug, Clone, Copy)]
pub struct PushProtocol {
    /// Walking time before the push, s.
    pub settle_s: f32,
    /// Window after the push, s.
    pub window_s: f32,
    /// Tracking error below which the robot counts as recovered, m/s.
    pub threshold: f32,
    /// How long the error must stay below the threshold, s.
    pub hold_s: f32,
}

impl Default for PushProtocol {
    fn default() -> Self {
        Self {
            settle_s: 3.0,
            window_s: 3.0,
            threshold: 0.3,
            hold_s: 0.5,
        }
    }
}

/// Per-env outcome of one push.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PushOutcome {
    /// Fell inside the window (a failure).
    pub fell: bool,
    /// Seconds from the push to the start of the first hold period below the threshold.
    pub recovery_s: Option<f32>,
    /// Largest tracking error in the window, m/s.
    pub peak_error: f32,
    /// Sum of rewards in the window.
    pub post_push_return: f32,
}

/// Scores one env's post-push trace: the tracking errors of the steps it stood through, the
/// rewards of every window step (the fall step included), and whether it fell in the window;
/// `hold` steps below `threshold` in a row count as recovered, unless it fell.
pub fn score_push(errors: &[f32], rewards: &[f32], fell: bool, threshold: f32, hold: usize, dt: f32) -> PushOutcome {
    let peak_error = errors.iter().copied().fold(0.0, f32::max);
    let post_push_return = rewards.iter().sum();
    if fell {
        // A fall is a failure, whatever the error did before it.
        return PushOutcome {
            fell: true,
            recovery_s: None,
            peak_error,
            post_push_return,
        };
    }
    let mut run = 0;
    let mut recovery_s = None;
    for (k, e) in errors.iter().enumerate() {
        run = if *e < threshold { run + 1 } else { 0 };
        if run >= hold {
            recovery_s = Some((k + 1 - hold) as f32 * dt);
            break;
        }
    }
    PushOutcome {
        fell: false,
        recovery_s,
        peak_error,
        post_push_return,
    }
}

/// One magnitude's row: the rates are over the pushed episodes only, and null when none was
/// pushed (every episode fell before the push): a policy that never stood has no recovery rate,
/// not a rate of 0.
pub fn magnitude_summary(
    magnitude: f32,
    episodes: usize,
    fell_before_push: usize,
    outcomes: &[PushOutcome],
) -> serde_json::Value {
    let mean = |values: Vec<f64>| -> Option<f64> {
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    };
    let share = |hits: usize| -> Option<f64> { (!outcomes.is_empty()).then(|| hits as f64 / outcomes.len() as f64) };
    let recovered: Vec<f64> = outcomes.iter().filter_map(|o| o.recovery_s.map(f64::from)).collect();
    json!({
        "magnitude": magnitude,
        "episodes": episodes,
        "pushed": outcomes.len(),
        "fell_before_push": fell_before_push,
        "fall_rate": share(outcomes.iter().filter(|o| o.fell).count()),
        "recovery_rate": share(recovered.len()),
        "mean_recovery_s": mean(recovered),
        "mean_peak_error": mean(outcomes.iter().map(|o| o.peak_error as f64).collect()),
        "mean_post_push_return": mean(outcomes.iter().map(|o| o.post_push_return as f64).collect()),
    })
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
) -> anyhow::Result<serde_json::Value> {
    let dt = cfg.control_dt_s();
    let push_step = (protocol.settle_s / dt).round() as u32;
    let window = (protocol.window_s / dt).round() as usize;
    let hold = (protocol.hold_s / dt).round() as usize;
    let mut out = Vec::new();
    for (mi, &m) in magnitudes.iter().enumerate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ((mi as u64 + 101) << 32));
        let pushes: Vec<Vec<PushEvent>> = (0..episodes)
            .map(|_| pushes_for(&mut rng, &[push_step], (m, m)))
            .collect();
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
                    }
                }
            },
        )?;
        let outcomes: Vec<PushOutcome> = (0..episodes)
            .filter(|&i| !fell_before[i])
            .map(|i| score_push(&errors[i], &rewards[i], fell[i], protocol.threshold, hold, dt))
            .collect();
        let fell_before_push = fell_before.iter().filter(|f| **f).count();
        out.push(magnitude_summary(m, episodes, fell_before_push, &outcomes));
    }
    Ok(json!({
        "protocol": {
            "settle_s": round6(protocol.settle_s), "window_s": round6(protocol.window_s),
            "threshold_m_s": round6(protocol.threshold), "hold_s": round6(protocol.hold_s),
        },
        "magnitudes": out,
    }))
}
