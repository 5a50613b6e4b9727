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
//!
//! Each randomized condition also says where its falls come from ([`Falls`]): how many came
//! within 3 s of a push, the pushes and the falls after them per push-speed band and per push
//! direction in the robot's frame, and per dynamics factor the fall rate of the episodes drawn
//! from the low and the high third of its range, so a result reads as "the 2 m/s pushes against
//! its walk fell it" or "low friction fell it", not only as a survival figure.

use serde::{Deserialize, Serialize};
use sim::config::RandomizationConfig;
use sim::dynamics::{N_TARGETS, TARGET_NAMES, normalize_targets};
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
    /// Where the falls came from (absent from evaluations written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub falls: Option<Falls>,
}

/// Where the falls of one randomized condition came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Falls {
    /// Episodes that ended in a fall (a termination, diverged physics included).
    pub total: usize,
    /// Falls within [`FALL_AFTER_PUSH_S`] of the episode's latest push, put down to that push.
    pub after_a_push: usize,
    /// Per push-speed band (the condition's push range in thirds): the pushes given and the
    /// falls put down to one of them.
    pub by_push_speed: Vec<PushBand>,
    /// The same per push direction in the robot's yaw frame ([`PUSH_SECTORS`]: a quarter of the
    /// circle each; "forward" is a velocity change toward the way the robot faces, "backward"
    /// one toward its back, against its walk).
    #[serde(default)]
    pub by_push_direction: Vec<PushSector>,
    /// Per randomized dynamics factor: the episodes drawn from the low and the high third of its
    /// range, and how many of them fell.
    pub by_factor: Vec<FactorFalls>,
}

/// The pushes of one speed band and the falls put down to them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PushBand {
    /// The band's speeds, m/s (`lo` <= speed < `hi`; the last band includes `hi`).
    pub speed_m_s: [f32; 2],
    /// Pushes in the band.
    pub pushes: usize,
    /// Falls within [`FALL_AFTER_PUSH_S`] of a push in the band.
    pub falls_after: usize,
}

/// The pushes of one direction sector and the falls put down to them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PushSector {
    /// Sector ([`PUSH_SECTORS`]).
    pub sector: String,
    /// Pushes in the sector.
    pub pushes: usize,
    /// Falls within [`FALL_AFTER_PUSH_S`] of a push in the sector.
    pub falls_after: usize,
}

/// Push-direction sectors of the velocity change, counter-clockwise from the robot's facing
/// direction; a push exactly on a boundary (±45°, ±135°) goes to the next sector
/// counter-clockwise.
pub const PUSH_SECTORS: [&str; 4] = ["forward", "left", "backward", "right"];

/// The sector of a push of `dv` (forward, left) in the robot's yaw frame.
fn sector_of([forward, left]: [f32; 2]) -> usize {
    let quarter = std::f32::consts::FRAC_PI_2;
    // Sector 0 is centred on the facing direction: shift by half a quarter before binning.
    let angle = (left.atan2(forward) + quarter / 2.0).rem_euclid(std::f32::consts::TAU);
    ((angle / quarter) as usize).min(3)
}

/// One dynamics factor's falls at the two ends of its range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactorFalls {
    /// Factor (`sim::dynamics::TARGET_NAMES`).
    pub factor: String,
    /// Episodes drawn from the low third of the range.
    pub low_third: ThirdFalls,
    /// Episodes drawn from the high third of the range.
    pub high_third: ThirdFalls,
}

/// The episodes in one third of a factor's range and their falls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ThirdFalls {
    /// Episodes whose factor lay in the third.
    pub episodes: usize,
    /// The fraction of them that fell (`None`: no episode).
    pub fall_rate: Option<f64>,
}

/// A fall this soon after a push is put down to it, s.
pub const FALL_AFTER_PUSH_S: f32 = 3.0;

/// How far inside a third a normalized factor value must be: integer factors (the action delay
/// over 0..=3) land exactly on the thirds' edges, and rounding must not put one edge in and
/// the other out.
const THIRD_EDGE_TOLERANCE: f32 = 1e-3;

/// One finished evaluation episode: its summary, its tracking error outside the pushes' windows
/// (NaN if no step counted) and its pushes (episode step, velocity change (forward, left) in
/// the robot's yaw frame, m/s).
#[derive(Debug, Clone)]
struct EpisodeRecord {
    summary: EpisodeSummary,
    tracking_outside_pushes: f64,
    pushes: Vec<(u32, [f32; 2])>,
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
    let records = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
    let (full, mean_return) = outcome_shares(&records);
    let mean_track = mean_finite(records.iter().map(|r| r.summary.tracking_error_xy as f64));
    Ok(WalkingEval {
        policy_version: driver.policy_version(),
        episodes: records.len(),
        eval_seed: seed,
        timeout_fraction: full,
        mean_length: records.iter().map(|r| r.summary.length as f64).sum::<f64>() / records.len() as f64,
        mean_return,
        tracking_error_xy: finite(mean_track),
        walking: full >= 0.95 && mean_track <= 0.15,
        under_randomization: None,
        checkpoint: None,
    })
}

/// The fraction of `records` that reached the time limit, and their mean return.
fn outcome_shares(records: &[EpisodeRecord]) -> (f64, f64) {
    let n = records.len() as f64;
    let full = records.iter().filter(|r| !r.summary.reason.is_termination()).count() as f64 / n;
    (
        full,
        records.iter().map(|r| r.summary.total_reward as f64).sum::<f64>() / n,
    )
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
        let dt = cfg.control_dt_s();
        let randomization = cfg.task.randomization.clone();
        let push_magnitude = cfg.task.pushes.magnitude;
        let records = run_full_episodes(driver, cfg, episodes, envs, seed, threads)?;
        let after_push_steps = (FALL_AFTER_PUSH_S / dt).round() as u32;
        let falls = falls(&records, after_push_steps, push_magnitude, &randomization);
        let (full, mean_return) = outcome_shares(&records);
        let mean_track = mean_finite(records.iter().map(|r| r.tracking_outside_pushes));
        Ok(RandomizedOutcome {
            episodes: records.len(),
            full_episode_fraction: full,
            diverged: records
                .iter()
                .filter(|r| r.summary.reason == sim::EndReason::Diverged)
                .count(),
            mean_return,
            tracking_error_xy_outside_pushes: finite(mean_track),
            meets_criterion: full >= 0.8 && mean_track <= 0.25,
            falls: Some(falls),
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

/// Where the falls of `records` came from: a fall within `after_push_steps` of the episode's
/// latest push is put down to that push; push bands are `push_magnitude` in thirds; factor thirds
/// are of `randomization`'s ranges.
fn falls(
    records: &[EpisodeRecord],
    after_push_steps: u32,
    push_magnitude: [f32; 2],
    randomization: &RandomizationConfig,
) -> Falls {
    let fell = |r: &EpisodeRecord| r.summary.reason.is_termination();
    let [lo, hi] = push_magnitude;
    let width = (hi - lo) / 3.0;
    // Speeds outside the range (none under the protocol) go to the nearest band.
    let band_of = |speed: f32| (((speed - lo) / width).floor().max(0.0) as usize).min(2);
    let mut by_push_speed: Vec<PushBand> = (0..3)
        .map(|k| PushBand {
            speed_m_s: [lo + k as f32 * width, lo + (k + 1) as f32 * width],
            pushes: 0,
            falls_after: 0,
        })
        .collect();
    let mut by_push_direction: Vec<PushSector> = PUSH_SECTORS
        .iter()
        .map(|s| PushSector {
            sector: s.to_string(),
            pushes: 0,
            falls_after: 0,
        })
        .collect();
    let mut after_a_push = 0;
    for r in records {
        for &(_, [f, l]) in &r.pushes {
            by_push_speed[band_of(f.hypot(l))].pushes += 1;
            by_push_direction[sector_of([f, l])].pushes += 1;
        }
        let latest = r
            .pushes
            .last()
            .filter(|(step, _)| r.summary.length.saturating_sub(*step) <= after_push_steps);
        if let (true, Some(&(_, [f, l]))) = (fell(r), latest) {
            after_a_push += 1;
            by_push_speed[band_of(f.hypot(l))].falls_after += 1;
            by_push_direction[sector_of([f, l])].falls_after += 1;
        }
    }
    let normalized: Vec<[f32; N_TARGETS]> = records
        .iter()
        .map(|r| normalize_targets(&r.summary.dynamics.targets(), randomization).0)
        .collect();
    let (_, randomized) = normalize_targets(&[0.0; N_TARGETS], randomization);
    let third = |k: usize, in_third: fn(f32) -> bool| {
        let outcomes: Vec<bool> = records
            .iter()
            .zip(&normalized)
            .filter(|(_, n)| in_third(n[k]))
            .map(|(r, _)| fell(r))
            .collect();
        let episodes = outcomes.len();
        let falls = outcomes.iter().filter(|f| **f).count();
        ThirdFalls {
            episodes,
            fall_rate: (episodes > 0).then(|| falls as f64 / episodes as f64),
        }
    };
    let by_factor = (0..N_TARGETS)
        .filter(|&k| randomized[k])
        .map(|k| FactorFalls {
            factor: TARGET_NAMES[k].to_string(),
            low_third: third(k, |x| x < -1.0 / 3.0 - THIRD_EDGE_TOLERANCE),
            high_third: third(k, |x| x > 1.0 / 3.0 + THIRD_EDGE_TOLERANCE),
        })
        .collect();
    Falls {
        total: records.iter().filter(|r| fell(r)).count(),
        after_a_push,
        by_push_speed,
        by_push_direction,
        by_factor,
    }
}

/// Runs `episodes` full episodes (each env exactly its share, so short episodes do not crowd out
/// long ones). Returns, per episode, its summary, its mean tracking error over the steps at
/// t >= 2 s that are not within `PUSH_EXCLUSION_S` of a push (NaN if there were none), and its
/// pushes. A push is seen on the step after it; one on an episode's last step (pushes come 5-10 s
/// apart, so rarely) is not recorded, and of two in the same step only one is.
fn run_full_episodes(
    driver: &mut CheckpointDriver,
    cfg: SimConfig,
    episodes: usize,
    envs: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<EpisodeRecord>> {
    let dt = cfg.control_dt_s();
    let from_step = (2.0 / dt).round() as u32;
    let exclusion = (PUSH_EXCLUSION_S / dt).round() as u32;
    let n_envs = envs.min(episodes).max(1);
    let per_env: Vec<usize> = (0..n_envs)
        .map(|i| episodes / n_envs + usize::from(i < episodes % n_envs))
        .collect();
    let mut venv = VecEnv::new(cfg, n_envs, seed, 0, threads)?;
    driver.reset(n_envs);
    let mut done: Vec<Vec<EpisodeRecord>> = vec![Vec::new(); n_envs];
    // Per env: (sum, count) of the tracking errors of the current episode's counted steps, and
    // the episode's pushes so far.
    let mut acc = vec![(0.0f64, 0u32); n_envs];
    let mut pushes: Vec<Vec<(u32, [f32; 2])>> = vec![Vec::new(); n_envs];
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
            if let (false, Some(since), Some(dv)) = (ended[i], env.steps_since_push(), env.last_push_dv()) {
                let at = env.step_in_episode() - since;
                if pushes[i].last().map(|p| p.0) != Some(at) {
                    pushes[i].push((at, dv));
                }
            }
        }
        for (i, summary) in step.episodes {
            let (sum, count) = std::mem::take(&mut acc[i]);
            let pushes = std::mem::take(&mut pushes[i]);
            if done[i].len() < per_env[i] {
                let tracking_outside_pushes = if count > 0 { sum / count as f64 } else { f64::NAN };
                done[i].push(EpisodeRecord {
                    summary,
                    tracking_outside_pushes,
                    pushes,
                });
            }
        }
        obs = step.obs;
    }
    Ok(done.into_iter().flatten().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::EndReason;
    use sim::dynamics::{DynamicsParams, target_ranges};

    /// An episode of `length` steps that fell (or timed out), with `friction` and forward
    /// `pushes` (episode step, speed).
    fn record(length: u32, fell: bool, friction: f32, pushes: &[(u32, f32)]) -> EpisodeRecord {
        record_dv(
            length,
            fell,
            friction,
            &pushes.iter().map(|&(s, v)| (s, [v, 0.0])).collect::<Vec<_>>(),
        )
    }

    fn record_dv(length: u32, fell: bool, friction: f32, pushes: &[(u32, [f32; 2])]) -> EpisodeRecord {
        EpisodeRecord {
            summary: EpisodeSummary {
                length,
                reason: if fell {
                    EndReason::BodyContact
                } else {
                    EndReason::TimeLimit
                },
                total_reward: 0.0,
                terms: vec![],
                tracking_error_xy: 0.1,
                tracking_error_yaw: 0.1,
                distance_m: 1.0,
                dynamics: DynamicsParams {
                    friction,
                    ..DynamicsParams::nominal()
                },
            },
            tracking_outside_pushes: 0.1,
            pushes: pushes.to_vec(),
        }
    }

    #[test]
    fn falls_are_put_down_to_the_latest_push_by_speed_band_and_to_the_factor_thirds() {
        let randomization = spec::task_randomization("randomized").expect("the randomized preset");
        let [lo, hi] = target_ranges(&randomization)[0];
        let at = |x: f32| lo + x * (hi - lo);
        let (low, mid, high) = (at(0.05), at(0.5), at(0.95));
        let after_push = 150;
        let records = [
            // Survived pushes at each band's lower edge and at the top of the range.
            record(1000, false, high, &[(300, 0.5), (500, 1.0), (700, 1.5), (900, 2.0)]),
            // Fell exactly 3 s after a 1.7 m/s push: put down to it.
            record(450, true, low, &[(300, 1.7)]),
            // Fell 12 s after a 1.2 m/s push: not put down to it.
            record(900, true, low, &[(300, 1.2)]),
            // Fell before any push.
            record(200, true, high, &[]),
            // Fell 1 s after its second push (1.2 m/s, to its left), 9 s after its first (0.7
            // m/s, forward): put down to the latest.
            record_dv(750, true, mid, &[(300, [0.7, 0.0]), (700, [0.0, 1.2])]),
        ];
        let f = falls(&records, after_push, [0.5, 2.0], &randomization);
        assert_eq!((f.total, f.after_a_push), (4, 2));
        let bands: Vec<(usize, usize)> = f.by_push_speed.iter().map(|b| (b.pushes, b.falls_after)).collect();
        assert_eq!(bands, [(2, 0), (3, 1), (3, 1)]);
        assert_eq!(f.by_push_speed[1].speed_m_s, [1.0, 1.5]);
        let sectors: Vec<(&str, usize, usize)> = f
            .by_push_direction
            .iter()
            .map(|d| (d.sector.as_str(), d.pushes, d.falls_after))
            .collect();
        assert_eq!(
            sectors,
            [("forward", 7, 1), ("left", 1, 1), ("backward", 0, 0), ("right", 0, 0)]
        );
        let friction = f
            .by_factor
            .iter()
            .find(|x| x.factor == "friction")
            .expect("friction is randomized");
        // The mid-range episode is in neither third.
        assert_eq!(
            friction.low_third,
            ThirdFalls {
                episodes: 2,
                fall_rate: Some(1.0)
            }
        );
        assert_eq!(
            friction.high_third,
            ThirdFalls {
                episodes: 2,
                fall_rate: Some(0.5)
            }
        );
        let (_, randomized) = normalize_targets(&[0.0; N_TARGETS], &randomization);
        assert_eq!(f.by_factor.len(), randomized.iter().filter(|r| **r).count());
    }

    #[test]
    fn an_integer_factor_on_the_thirds_edges_puts_neither_edge_in_a_third() {
        let randomization = spec::task_randomization("randomized").expect("the randomized preset");
        let [lo, hi] = randomization.delay_steps;
        assert_eq!((lo, hi), (0, 3), "the test assumes delays of 0..=3 steps");
        let records: Vec<EpisodeRecord> = (0..=3)
            .map(|d| {
                let mut r = record(1000, false, 1.0, &[]);
                r.summary.dynamics.delay_steps = d;
                r
            })
            .collect();
        let f = falls(&records, 150, [0.5, 2.0], &randomization);
        let delay = f
            .by_factor
            .iter()
            .find(|x| x.factor == "delay_steps")
            .expect("delay is randomized");
        assert_eq!((delay.low_third.episodes, delay.high_third.episodes), (1, 1));
    }

    #[test]
    fn push_sectors_are_quarters_centred_on_the_robots_four_directions() {
        let cases = [
            ([1.0, 0.0], "forward"),
            ([1.0, 0.9], "forward"),
            ([1.0, -0.9], "forward"),
            ([1.0, 1.1], "left"),
            ([0.0, 1.0], "left"),
            ([-1.0, 0.1], "backward"),
            ([-1.0, -0.1], "backward"),
            ([0.0, -1.0], "right"),
            ([1.0, -1.1], "right"),
        ];
        for (dv, sector) in cases {
            assert_eq!(PUSH_SECTORS[sector_of(dv)], sector, "{dv:?}");
        }
    }
}
