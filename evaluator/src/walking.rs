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

use serde_json::json;
use sim::{EpisodeSummary, SimConfig, VecEnv};

use crate::protocol::{in_distribution, under_randomization};
use actor::CheckpointDriver;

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
) -> anyhow::Result<serde_json::Value> {
    let cfg = in_distribution(task);
    let (eps, _) = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
    let (full, mean_return) = outcome_shares(&eps);
    let mean_track = mean_finite(eps.iter().map(|e| e.tracking_error_xy as f64));
    Ok(json!({
        "policy_version": driver.policy_version(),
        "episodes": eps.len(),
        "eval_seed": seed,
        "timeout_fraction": full,
        "mean_length": eps.iter().map(|e| e.length as f64).sum::<f64>() / eps.len() as f64,
        "mean_return": mean_return,
        "tracking_error_xy": mean_track,
        "walking": full >= 0.95 && mean_track <= 0.15,
    }))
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
) -> anyhow::Result<serde_json::Value> {
    let mut out = serde_json::Map::new();
    for (name, pushes) in [("with_pushes", true), ("without_pushes", false)] {
        let cfg = under_randomization(task.clone(), pushes)?;
        let (eps, track) = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
        let (full, mean_return) = outcome_shares(&eps);
        let mean_track = mean_finite(track.into_iter());
        out.insert(
            name.into(),
            json!({
                "episodes": eps.len(),
                "full_episode_fraction": full,
                "diverged": eps.iter().filter(|e| e.reason == sim::EndReason::Diverged).count(),
                "mean_return": mean_return,
                "tracking_error_xy_outside_pushes": mean_track,
                "meets_criterion": full >= 0.8 && mean_track <= 0.25,
            }),
        );
    }
    out.insert(
        "walks_under_randomization".into(),
        out["with_pushes"]["meets_criterion"].clone(),
    );
    Ok(serde_json::Value::Object(out))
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
