//! Interventions on DynaMITE's factor subspaces: each subspace clamped to its mean, and to its
//! mean with its physics parameter pinned at either end of its range, against the unclamped run.

use actor::CheckpointDriver;
use serde::{Deserialize, Serialize};
use sim::dynamics::DynamicsPins;
use sim::{SimConfig, VecEnv};

use super::representation::Skipped;

/// The interventions' result (`suite.json`'s `interventions`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum InterventionsResult {
    /// The clamped runs.
    Run(Box<Interventions>),
    /// Why there were none.
    Skipped(Skipped),
}

/// Clamps of DynaMITE's factor subspaces against the unclamped run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Interventions {
    /// Envs per run.
    pub envs: usize,
    /// Control steps per run.
    pub steps: usize,
    /// The unclamped run's reward per env step.
    pub baseline_reward_per_step: f64,
    /// The unclamped run's falls per 1000 env steps.
    pub baseline_falls_per_1000_steps: f64,
    /// What each clamp holds the subspace at.
    pub clamped_to: String,
    /// Per factor subspace.
    pub factors: Vec<FactorIntervention>,
}

/// One run with a clamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClampedRun {
    /// Reward per env step.
    pub reward_per_step: f64,
    /// Its change against the unclamped run.
    pub delta_reward_per_step: f64,
    /// Falls per 1000 env steps.
    pub falls_per_1000_steps: f64,
    /// Its change against the unclamped run.
    pub delta_falls_per_1000_steps: f64,
    /// RMS change of the mean action on the same inputs.
    pub action_change_rms: f64,
}

/// A factor subspace clamped to its mean, and to its mean at each end of its parameter's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FactorIntervention {
    /// Subspace name.
    pub factor: String,
    /// Its latent dimensions, [start, end).
    pub dims: [usize; 2],
    /// Clamped to its mean over the unclamped run.
    #[serde(flatten)]
    pub to_mean: ClampedRun,
    /// Clamped to its mean over runs with the parameter pinned at each end of its range.
    pub clamped_to_level_means: Vec<LevelClamp>,
}

/// A clamp to the subspace's mean at one end of its parameter's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelClamp {
    /// The parameter pinned.
    pub parameter: String,
    /// Its value.
    pub pinned_at: f64,
    /// RMS distance of the level's mean from the unclamped mean.
    pub latent_shift_rms: f64,
    /// The clamped run.
    #[serde(flatten)]
    pub run: ClampedRun,
}

/// Runs the policy `steps` control steps on `envs` envs under `pins` with an optional latent
/// clamp; returns (mean reward per step, falls per 1000 env steps, RMS change of the mean action
/// against the unclamped model on the same inputs, mean latent).
fn intervention_run(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    pins: DynamicsPins,
    clamp: Option<&policy::LatentClamp>,
    (envs, steps, seed, threads): (usize, usize, u64, usize),
) -> anyhow::Result<(f64, f64, f64, Vec<f64>)> {
    let mut venv = VecEnv::new(cfg.clone(), envs, seed, 0, threads)?;
    venv.set_pins(pins);
    // Pins take effect at a reset.
    venv.reset_all();
    driver.reset(envs);
    let (mut reward, mut falls, mut sq, mut count) = (0.0f64, 0usize, 0.0f64, 0usize);
    let mut z_sum: Vec<f64> = Vec::new();
    let mut obs = venv.observations();
    for _ in 0..steps {
        let (acted, free) = driver.act_intervened(&obs, clamp)?;
        if let Some((z, d)) = &acted.features {
            if z_sum.is_empty() {
                z_sum = vec![0.0; *d];
            }
            for row in z.chunks_exact(*d) {
                for (acc, x) in z_sum.iter_mut().zip(row) {
                    *acc += f64::from(*x);
                }
            }
        }
        if let Some(free) = free {
            sq += acted
                .means
                .iter()
                .zip(&free)
                .map(|(a, b)| f64::from(a - b).powi(2))
                .sum::<f64>();
            count += free.len();
        }
        let step = venv.step(&acted.actions);
        reward += step.rewards.iter().map(|&r| f64::from(r)).sum::<f64>();
        falls += step.terminated.iter().filter(|&&t| t).count();
        let ended: Vec<bool> = (0..envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
        driver.after_step(&acted.actions, &ended);
        obs = step.obs;
    }
    let samples = (envs * steps) as f64;
    let z_mean = z_sum.iter().map(|s| s / samples).collect();
    Ok((
        reward / samples,
        falls as f64 / samples * 1000.0,
        (sq / count.max(1) as f64).sqrt(),
        z_mean,
    ))
}

/// The physics pins at the low and high ends of the task's range of the parameter that each
/// DynaMITE factor subspace (friction, mass, motor, contact, delay) is trained to predict.
pub(super) fn factor_level_pins(cfg: &SimConfig) -> [(&'static str, [(f64, DynamicsPins); 2]); 5] {
    let r = &cfg.task.randomization;
    let ends = |range: [f32; 2], pin: fn(&mut DynamicsPins, f32)| {
        range.map(|v| {
            let mut p = DynamicsPins::default();
            pin(&mut p, v);
            (f64::from(v), p)
        })
    };
    [
        ("friction", ends(r.friction, |p, v| p.friction = Some(v))),
        ("added_mass", ends(r.added_mass, |p, v| p.added_mass = Some(v))),
        (
            "motor_strength",
            ends(r.motor_strength, |p, v| p.motor_strength = Some(v)),
        ),
        (
            "contact_stiffness_hz",
            ends(r.contact_stiffness_hz, |p, v| p.contact_stiffness_hz = Some(v)),
        ),
        (
            "delay_steps",
            ends(r.delay_steps.map(|d| d as f32), |p, v| p.delay_steps = Some(v as u32)),
        ),
    ]
}

/// One clamped run on the task's own dynamics: the latent dimensions from `start` held at
/// `values`; its reward, falls and action change, and their change against `base` (the
/// unclamped run's reward per step and falls per 1000 steps).
fn clamped_run(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    start: usize,
    values: &[f64],
    (base_reward, base_falls): (f64, f64),
    run: (usize, usize, u64, usize),
) -> anyhow::Result<ClampedRun> {
    let clamp = policy::LatentClamp {
        start,
        values: values.iter().map(|&x| x as f32).collect(),
    };
    let (reward, falls, action_rms, _) = intervention_run(driver, cfg, DynamicsPins::default(), Some(&clamp), run)?;
    Ok(ClampedRun {
        reward_per_step: reward,
        delta_reward_per_step: reward - base_reward,
        falls_per_1000_steps: falls,
        delta_falls_per_1000_steps: falls - base_falls,
        action_change_rms: action_rms,
    })
}

/// Interventions on DynaMITE's factor subspaces, each run on the task's own dynamics: every
/// subspace clamped (a) to its mean over the unclamped run, and (b) to its mean over a run with
/// that subspace's physics parameter pinned at the low or the high end of its range ("values
/// from other factor levels": the policy is told the dynamics are at that end while they are
/// not). Reported per clamp: reward per step, falls per 1000 steps, their change against the
/// unclamped run, and the RMS change of the mean action on the same inputs.
pub fn run_interventions(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    envs: usize,
    steps: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<InterventionsResult> {
    let pc = driver.config().clone();
    if pc.kind != policy::ModelKind::Dynamite
        || pc.latent != policy::LatentKind::Factorized
        || !pc.head_input().reads_latent()
    {
        return Ok(InterventionsResult::Skipped(Skipped {
            skipped: "interventions need DynaMITE heads conditioned on a factorized latent".into(),
        }));
    }
    let run = (envs, steps, seed, threads);
    let free = DynamicsPins::default();
    let (base_reward, base_falls, _, z_mean) = intervention_run(driver, cfg, free, None, run)?;
    let names = ["friction", "mass", "motor", "contact", "delay"];
    let levels = factor_level_pins(cfg);
    let mut start = 0;
    let mut rows = Vec::new();
    for ((name, &width), (parameter, ends)) in names.iter().zip(&pc.factor_latent_dims).zip(&levels) {
        let base = (base_reward, base_falls);
        let to_mean = clamped_run(driver, cfg, start, &z_mean[start..start + width], base, run)?;
        let mut swaps = Vec::new();
        for (value, pins) in ends {
            let (_, _, _, z_level) = intervention_run(driver, cfg, *pins, None, run)?;
            let level = &z_level[start..start + width];
            let swap = clamped_run(driver, cfg, start, level, base, run)?;
            // How far the level's mean lies from the unclamped mean (0: the subspace does not
            // respond to this parameter, so the clamp cannot tell the policy anything new).
            let shift = level
                .iter()
                .zip(&z_mean[start..start + width])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                / width as f64;
            swaps.push(LevelClamp {
                parameter: (*parameter).into(),
                pinned_at: *value,
                latent_shift_rms: shift.sqrt(),
                run: swap,
            });
        }
        rows.push(FactorIntervention {
            factor: (*name).into(),
            dims: [start, start + width],
            to_mean,
            clamped_to_level_means: swaps,
        });
        start += width;
    }
    Ok(InterventionsResult::Run(Box::new(Interventions {
        envs,
        steps,
        baseline_reward_per_step: base_reward,
        baseline_falls_per_1000_steps: base_falls,
        clamped_to: "the subspace's mean over the unclamped run; clamped_to_level_means: its mean over a run with the parameter pinned at each end of its range".into(),
        factors: rows,
    })))
}
