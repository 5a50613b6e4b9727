//! The walking criterion (`dynamite eval --ckpt …`): the in-distribution evaluation.
//!
//! A fixed number of full episodes (each env runs exactly its share, so short episodes do not
//! crowd out long ones), deterministic mean action, no observation noise, nominal dynamics, no
//! pushes, commands vx ~ U(0.5, 1.0) m/s with vy = wz = 0 held for the whole episode, fixed seed.
//! Tracking error: |v_xy - cmd_xy| of the true base velocity in the yaw-aligned frame, averaged
//! over t >= 2 s of each episode.
//!
//! The same episodes are then run under randomization: dynamics drawn from the `randomized`
//! task's full ranges whatever the policy trained on, with and without pushes of U(0.5, 2.0) m/s
//! at random 5-10 s intervals (the first after 5-10 s). A policy walks under randomization when,
//! with pushes, at least 80 % of the episodes reach the time limit and the mean tracking error
//! (t >= 2 s, leaving out the 2 s after each push) is at most 0.25 m/s.

use serde::{Deserialize, Serialize};
use sim::{EpisodeSummary, SimConfig, VecEnv};
use spec::json::finite;

use crate::protocol::{in_distribution, under_randomization};
use actor::CheckpointDriver;

/// The in-distribution evaluation (`id.json`, the evaluator's per-checkpoint line).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WalkingEval {
    /// Checkpoint version evaluated.
    pub policy_version: u64,
    /// Full episodes run.
    pub episodes: usize,
    /// Evaluation seed.
    pub eval_seed: u64,
    /// Fraction of the episodes that reached the time limit.
    pub timeout_fraction: f64,
    /// Mean episode length, control steps.
    pub mean_length: f64,
    /// Mean episode return.
    pub mean_return: f64,
    /// Mean tracking error over t >= 2 s, m/s (`None`: no episode lasted 2 s).
    pub tracking_error_xy: Option<f64>,
    /// The walking criterion: >= 95 % time-outs and tracking error <= 0.15 m/s.
    pub walking: bool,
    /// The same episodes under randomization (absent from evaluations that did not run it,
    /// and from those written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub under_randomization: Option<UnderRandomization>,
    /// The checkpoint file evaluated (`dynamite eval` and the study write it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<String>,
}

impl WalkingEval {
    /// Whether the policy walks under randomization (false when that was not evaluated).
    pub fn walks_under_randomization(&self) -> bool {
        self.under_randomization
            .as_ref()
            .is_some_and(|u| u.walks_under_randomization)
    }
}

/// The "walks under randomization" evaluation, with pushes (the criterion) and without.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UnderRandomization {
    /// With pushes of U(0.5, 2.0) m/s every 5-10 s.
    pub with_pushes: RandomizedOutcome,
    /// Without pushes.
    pub without_pushes: RandomizedOutcome,
    /// The criterion, met with pushes.
    pub walks_under_randomization: bool,
}

/// One condition of [`UnderRandomization`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomizedOutcome {
    /// Full episodes run.
    pub episodes: usize,
    /// Fraction that reached the time limit.
    pub full_episode_fraction: f64,
    /// Episodes whose physics diverged (ended as falls).
    pub diverged: usize,
    /// Mean episode return.
    pub mean_return: f64,
    /// Mean tracking error over t >= 2 s outside the 2 s after each push, m/s.
    pub tracking_error_xy_outside_pushes: Option<f64>,
    /// >= 80 % full episodes and tracking error <= 0.25 m/s.
    pub meets_criterion: bool,
}

/// Seconds after a push that the randomized criterion's tracking error leaves out.
const PUSH_EXCLUSION_S: f32 = 2.0;

/// Runs `episodes` full episodes of `driver` (mean action) on the in-distribution version of
/// `task` with eval seed `seed`, and summarizes them (the walking criterion included).
pub fn evaluate(
    driver: &mut CheckpointDriver,
    task: SimConfig,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<WalkingEval> {
    let cfg = in_distribution(task);
    let (eps, _) = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
    let (full, mean_return) = outcome_shares(&eps);
    let mean_track = mean_finite(eps.iter().map(|e| e.tracking_error_xy as f64));
    Ok(WalkingEval {
        policy_version: driver.policy_version(),
        episodes: eps.len(),
        eval_seed: seed,
        timeout_fraction: full,
        mean_length: eps.iter().map(|e| e.length as f64).sum::<f64>() / eps.len() as f64,
        mean_return,
        tracking_error_xy: finite(mean_track),
        walking: full >= 0.95 && mean_track <= 0.15,
        under_randomization: None,
        checkpoint: None,
    })
}

/// The fraction of `eps` that reached the time limit, and their mean return.
fn outcome_shares(eps: &[EpisodeSummary]) -> (f64, f64) {
    let n = eps.len() as f64;
    let full = eps.iter().filter(|e| !e.reason.is_termination()).count() as f64 / n;
    (full, eps.iter().map(|e| e.total_reward as f64).sum::<f64>() / n)
}

/// The "walks under randomization" evaluation: the episodes of `evaluate` under the `randomized`
/// task's dynamics, with pushes (the criterion) and without (reported beside it).
pub fn evaluate_under_randomization(
    driver: &mut CheckpointDriver,
    task: SimConfig,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<UnderRandomization> {
    let mut outcome = |pushes: bool| -> anyhow::Result<RandomizedOutcome> {
        let cfg = under_randomization(task.clone(), pushes)?;
        let (eps, track) = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
        let (full, mean_return) = outcome_shares(&eps);
        let mean_track = mean_finite(track.into_iter());
        Ok(RandomizedOutcome {
            episodes: eps.len(),
            full_episode_fraction: full,
            diverged: eps.iter().filter(|e| e.reason == sim::EndReason::Diverged).count(),
            mean_return,
            tracking_error_xy_outside_pushes: finite(mean_track),
            meets_criterion: full >= 0.8 && mean_track <= 0.25,
        })
    };
    let with_pushes = outcome(true)?;
    let without_pushes = outcome(false)?;
    Ok(UnderRandomization {
        walks_under_randomization: with_pushes.meets_criterion,
        with_pushes,
        without_pushes,
    })
}

fn mean_finite(values: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = values.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Runs `episodes` full episodes (each env exactly its share, so short episodes do not crowd out
/// long ones). Returns their summaries and, per episode, its mean tracking error over the steps
/// at t >= 2 s that are not within `PUSH_EXCLUSION_S` of a push (NaN if there were none).
fn run_full_episodes(
    driver: &mut CheckpointDriver,
    cfg: SimConfig,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<(Vec<EpisodeSummary>, Vec<f64>)> {
    let dt = cfg.control_dt_s();
    let from_step = (2.0 / dt).round() as u32;
    let exclusion = (PUSH_EXCLUSION_S / dt).round() as u32;
    let n_envs = envs.min(episodes).max(1);
    let per_env: Vec<usize> = (0..n_envs)
        .map(|i| episodes / n_envs + usize::from(i < episodes % n_envs))
        .collect();
    let mut venv = VecEnv::new(cfg, n_envs, seed, 0, threads)?;
    driver.reset(n_envs);
    let mut done: Vec<Vec<(EpisodeSummary, f64)>> = vec![Vec::new(); n_envs];
    // Per env: (sum, count) of the tracking errors of the current episode's counted steps.
    let mut acc = vec![(0.0f64, 0u32); n_envs];
    let mut obs = venv.observations();
    while done.iter().zip(&per_env).any(|(d, n)| d.len() < *n) {
        let actions = driver.act(&obs)?;
        let step = venv.step(&actions);
        let ended: Vec<bool> = (0..n_envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
        driver.after_step(&actions, &ended);
        for (i, env) in venv.envs().iter().enumerate() {
            // An env that ended has already been reset: its step belongs to the next episode.
            let counted =
                !ended[i] && env.step_in_episode() >= from_step && env.steps_since_push().is_none_or(|s| s > exclusion);
            if counted {
                acc[i].0 += env.tracking_error_xy() as f64;
                acc[i].1 += 1;
            }
        }
        for (i, ep) in step.episodes {
            let (sum, count) = std::mem::take(&mut acc[i]);
            if done[i].len() < per_env[i] {
                done[i].push((ep, if count > 0 { sum / count as f64 } else { f64::NAN }));
            }
        }
        obs = step.obs;
    }
    Ok(done.into_iter().flatten().unzip())
}
