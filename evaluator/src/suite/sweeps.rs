//! The OOD sweeps: levels pinned in the physics, one full episode per env, derived metrics.

use crate::stats::summarize;
use actor::CheckpointDriver;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use sim::dynamics::DynamicsPins;
use sim::{EpisodeSummary, PushEvent, SimConfig, VecEnv};

/// One level of a sweep.
#[derive(Debug, Clone)]
pub struct Level {
    /// Label in tables.
    pub label: String,
    /// Position on the plot's x axis.
    pub x: f64,
    /// Factors pinned in the physics.
    pub pins: DynamicsPins,
    /// Pushes at 5, 10 and 15 s with magnitudes ~ U(lo, hi) m/s in random directions.
    pub push: Option<(f32, f32)>,
}

/// A sweep: its name, x-axis label and levels (level 0 is the in-distribution reference).
#[derive(Debug, Clone)]
pub struct Sweep {
    /// Name.
    pub name: &'static str,
    /// X-axis label.
    pub x_label: &'static str,
    /// Levels.
    pub levels: Vec<Level>,
}

fn level(label: String, x: f64, pins: DynamicsPins, push: Option<(f32, f32)>) -> Level {
    Level { label, x, pins, push }
}

/// The study's sweeps and levels (study-facts §6), each pinned in the physics.
pub fn study_sweeps() -> Vec<Sweep> {
    let pins = |f: &dyn Fn(&mut DynamicsPins)| {
        let mut p = DynamicsPins::default();
        f(&mut p);
        p
    };
    let friction = [1.0f32, 0.7, 0.5, 0.3, 0.1];
    let pushes: [(f32, f32); 6] = [(0.0, 0.0), (0.5, 1.0), (1.0, 2.0), (2.0, 3.0), (3.0, 5.0), (5.0, 8.0)];
    let delays = [0u32, 1, 2, 3, 5];
    let unseen = [0u32, 3, 5, 7, 10];
    let motor = [1.0f32, 0.9, 0.8, 0.7, 0.6];
    let combined = [
        (1.0f32, (0.0f32, 0.0f32), 0u32),
        (0.7, (1.0, 2.0), 1),
        (0.5, (2.0, 3.0), 2),
        (0.3, (3.0, 5.0), 3),
        (0.1, (5.0, 8.0), 5),
    ];
    vec![
        Sweep {
            name: "friction",
            x_label: "friction coefficient",
            levels: friction
                .iter()
                .map(|&m| level(format!("mu {m}"), m as f64, pins(&|p| p.friction = Some(m)), None))
                .collect(),
        },
        Sweep {
            name: "push",
            x_label: "push magnitude (m/s, range midpoint)",
            levels: pushes
                .iter()
                .map(|&(lo, hi)| {
                    let push = (hi > 0.0).then_some((lo, hi));
                    level(
                        format!("{lo}-{hi} m/s"),
                        ((lo + hi) / 2.0) as f64,
                        DynamicsPins::default(),
                        push,
                    )
                })
                .collect(),
        },
        Sweep {
            name: "action_delay",
            x_label: "action delay (control steps)",
            levels: delays
                .iter()
                .map(|&d| level(format!("{d} steps"), d as f64, pins(&|p| p.delay_steps = Some(d)), None))
                .collect(),
        },
        Sweep {
            name: "action_delay_unseen",
            x_label: "action delay (control steps)",
            levels: unseen
                .iter()
                .map(|&d| level(format!("{d} steps"), d as f64, pins(&|p| p.delay_steps = Some(d)), None))
                .collect(),
        },
        Sweep {
            name: "motor_strength",
            x_label: "motor strength scale",
            levels: motor
                .iter()
                .map(|&m| level(format!("x{m}"), m as f64, pins(&|p| p.motor_strength = Some(m)), None))
                .collect(),
        },
        Sweep {
            name: "combined_shift",
            x_label: "combined shift level",
            levels: combined
                .iter()
                .enumerate()
                .map(|(i, &(mu, push, d))| {
                    level(
                        format!("L{i} (mu {mu}, push {}-{}, delay {d})", push.0, push.1),
                        i as f64,
                        pins(&|p| {
                            p.friction = Some(mu);
                            p.delay_steps = Some(d);
                        }),
                        (push.1 > 0.0).then_some(push),
                    )
                })
                .collect(),
        },
    ]
}

/// Random horizontal push vectors of magnitude ~ U(lo, hi) at the given episode steps.
pub(super) fn pushes_for(rng: &mut impl Rng, steps: &[u32], (lo, hi): (f32, f32)) -> Vec<PushEvent> {
    steps
        .iter()
        .map(|&step| {
            let angle = rng.random_range(0.0..std::f32::consts::TAU);
            let m = if hi > lo { rng.random_range(lo..hi) } else { lo };
            PushEvent {
                step,
                dv: [m * angle.cos(), m * angle.sin()],
            }
        })
        .collect()
}

/// Runs one full episode per env (`episodes` envs) under `pins` and per-env `pushes`; calls
/// `each_step` after every step with the batch result, until every env finished its first
/// episode. Returns the episodes in env order.
pub(super) fn run_episodes(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    pins: DynamicsPins,
    pushes: Vec<Vec<PushEvent>>,
    seed: u64,
    threads: usize,
    mut each_step: impl FnMut(&VecEnv, &sim::BatchStep, &[bool]),
) -> anyhow::Result<Vec<EpisodeSummary>> {
    let n = pushes.len();
    let mut venv = VecEnv::new(cfg.clone(), n, seed, 0, threads)?;
    venv.set_pins(pins);
    for (env, p) in venv.envs_mut().iter_mut().zip(pushes) {
        env.set_eval_pushes(p);
    }
    // Pins and pushes take effect at a reset.
    venv.reset_all();
    driver.reset(n);
    let mut done: Vec<Option<EpisodeSummary>> = vec![None; n];
    let mut obs = venv.observations();
    while done.iter().any(Option::is_none) {
        let actions = driver.act(&obs)?;
        let step = venv.step(&actions);
        let finished_before: Vec<bool> = done.iter().map(Option::is_some).collect();
        each_step(&venv, &step, &finished_before);
        let ended: Vec<bool> = (0..n).map(|i| step.terminated[i] || step.truncated[i]).collect();
        driver.after_step(&actions, &ended);
        for (i, ep) in step.episodes {
            if done[i].is_none() {
                done[i] = Some(ep);
            }
        }
        obs = step.obs;
    }
    Ok(done.into_iter().flatten().collect())
}

/// One sweep's results (an entry of `suite.json`'s `sweeps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepResult {
    /// Sweep name (`friction`, `push`, ...).
    pub name: String,
    /// X-axis label of its plot.
    pub x_label: String,
    /// Per level, in sweep order (level 0 is the in-distribution reference).
    pub levels: Vec<LevelResult>,
    /// Derived metrics over the levels' mean returns.
    pub derived: Derived,
}

/// One sweep level's outcomes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelResult {
    /// Label in tables.
    pub label: String,
    /// Position on the plot's x axis.
    pub x: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Mean return (`None` below two episodes, as are its spread and interval).
    pub mean_return: Option<f64>,
    /// Standard deviation of the returns.
    pub sd_return: Option<f64>,
    /// 95 % t-interval of the mean return.
    pub ci95_return: Option<[f64; 2]>,
    /// Fraction of episodes that fell.
    pub fall_rate: f64,
    /// Mean tracking error of the episodes that measured it, m/s.
    pub tracking_error_xy: Option<f64>,
    /// Mean episode length, control steps.
    pub mean_length: f64,
}

/// A sweep's derived metrics (`None` where a level has no mean return, or for the retention
/// when the reference return is 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Derived {
    /// Best minus worst level.
    pub sensitivity: Option<f64>,
    /// Mean of the two worst levels.
    pub severe_mean: Option<f64>,
    /// Worst level.
    pub worst_case: Option<f64>,
    /// Reference level minus the severe mean.
    pub degradation: Option<f64>,
    /// Severe mean over the reference level.
    pub retention: Option<f64>,
}

fn level_result(eps: &[EpisodeSummary], lvl: &Level) -> LevelResult {
    let returns: Vec<f64> = eps.iter().map(|e| e.total_reward as f64).collect();
    let s = summarize(&returns, 0.95).ok();
    let falls = eps.iter().filter(|e| e.reason.is_termination()).count();
    let track: Vec<f64> = eps
        .iter()
        .map(|e| e.tracking_error_xy as f64)
        .filter(|x| x.is_finite())
        .collect();
    LevelResult {
        label: lvl.label.clone(),
        x: lvl.x,
        episodes: eps.len(),
        mean_return: s.and_then(|s| spec::json::finite(s.mean)),
        sd_return: s.and_then(|s| spec::json::finite(s.sd)),
        ci95_return: s.map(|s| [s.ci_low, s.ci_high]),
        fall_rate: falls as f64 / eps.len().max(1) as f64,
        tracking_error_xy: if track.is_empty() {
            None
        } else {
            Some(track.iter().sum::<f64>() / track.len() as f64)
        },
        mean_length: eps.iter().map(|e| e.length as f64).sum::<f64>() / eps.len().max(1) as f64,
    }
}

/// Sensitivity, severe mean, worst case, degradation and retention of a sweep's mean returns.
pub fn derived(means: &[f64]) -> Derived {
    let mut sorted = means.to_vec();
    sorted.sort_by(f64::total_cmp);
    let severe = sorted.iter().take(2).sum::<f64>() / sorted.len().min(2) as f64;
    let id = means[0];
    let finite = spec::json::finite;
    Derived {
        sensitivity: finite(sorted[sorted.len() - 1] - sorted[0]),
        severe_mean: finite(severe),
        worst_case: finite(sorted[0]),
        degradation: finite(id - severe),
        retention: if id.abs() > 1e-12 { finite(severe / id) } else { None },
    }
}

/// Runs the sweeps.
pub fn run_sweeps(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<Vec<SweepResult>> {
    let step_s = cfg.control_dt_s();
    let push_steps: Vec<u32> = [5.0f32, 10.0, 15.0]
        .iter()
        .map(|t| (t / step_s).round() as u32)
        .collect();
    let mut out = Vec::new();
    for sweep in study_sweeps() {
        let mut levels = Vec::new();
        for (li, lvl) in sweep.levels.iter().enumerate() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ((li as u64 + 1) << 32));
            let pushes: Vec<Vec<PushEvent>> = (0..episodes)
                .map(|_| {
                    lvl.push
                        .map(|r| pushes_for(&mut rng, &push_steps, r))
                        .unwrap_or_default()
                })
                .collect();
            let eps = run_episodes(driver, cfg, lvl.pins, pushes, seed, threads, |_, _, _| {})?;
            levels.push(level_result(&eps, lvl));
        }
        let means: Vec<f64> = levels.iter().map(|l| l.mean_return.unwrap_or(f64::NAN)).collect();
        out.push(SweepResult {
            name: sweep.name.into(),
            x_label: sweep.x_label.into(),
            derived: derived(&means),
            levels,
        });
    }
    Ok(out)
}
