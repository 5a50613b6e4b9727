//! `dynamite eval --suite …`: the study's evaluation protocols on the simulation, done right.
//!
//! - **Sweeps** (friction, push magnitude, action delay, unseen action delay, motor strength,
//!   combined shift): each level pins its factor in the physics (every other factor nominal,
//!   no observation noise, commands vx ~ U(0.5, 1.0)), runs a fixed number of full episodes
//!   (one per env, in parallel over the env batch) with the mean action, and reports mean
//!   return with its 95 % t-interval, fall rate, tracking error and length; derived per sweep:
//!   sensitivity (max − min), severe mean (two worst levels), worst case, degradation
//!   (level 0 − severe) and retention (severe / level 0).
//! - **Push recovery**: walk for 3 s, one push of exact magnitude in a random horizontal
//!   direction, then a 3 s window: recovery time (first step from which the tracking error stays
//!   below the threshold for the hold period), peak error, post-push return; a fall is a
//!   failure, never a recovery.
//!
//! - **Representation**: the latent with the true factors on the task's domain randomization
//!   (probes, mutual information, disentanglement, geometry), and interventions that clamp each
//!   DynaMITE factor subspace to its mean.
//!
//! Results go to `<out>/suite.json`, `<out>/suite.md` and `<out>/*.png`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use actor::CheckpointDriver;
use evaluator::stats::summarize;
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use serde_json::json;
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
fn pushes_for(rng: &mut impl Rng, steps: &[u32], (lo, hi): (f32, f32)) -> Vec<PushEvent> {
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
fn run_episodes(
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

fn level_result(eps: &[EpisodeSummary]) -> serde_json::Value {
    let returns: Vec<f64> = eps.iter().map(|e| e.total_reward as f64).collect();
    let s = summarize(&returns, 0.95).ok();
    let falls = eps.iter().filter(|e| e.reason.is_termination()).count();
    let track: Vec<f64> = eps
        .iter()
        .map(|e| e.tracking_error_xy as f64)
        .filter(|x| x.is_finite())
        .collect();
    json!({
        "episodes": eps.len(),
        "mean_return": s.map(|s| s.mean),
        "sd_return": s.map(|s| s.sd),
        "ci95_return": s.map(|s| [s.ci_low, s.ci_high]),
        "fall_rate": falls as f64 / eps.len().max(1) as f64,
        "tracking_error_xy": if track.is_empty() { None } else { Some(track.iter().sum::<f64>() / track.len() as f64) },
        "mean_length": eps.iter().map(|e| e.length as f64).sum::<f64>() / eps.len().max(1) as f64,
    })
}

/// Sensitivity, severe mean, worst case, degradation and retention of a sweep's mean returns.
pub fn derived(means: &[f64]) -> serde_json::Value {
    let mut sorted = means.to_vec();
    sorted.sort_by(f64::total_cmp);
    let severe = sorted.iter().take(2).sum::<f64>() / sorted.len().min(2) as f64;
    let id = means[0];
    json!({
        "sensitivity": sorted[sorted.len() - 1] - sorted[0],
        "severe_mean": severe,
        "worst_case": sorted[0],
        "degradation": id - severe,
        "retention": if id.abs() > 1e-12 { Some(severe / id) } else { None },
    })
}

/// Runs the sweeps.
pub fn run_sweeps(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    episodes: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<serde_json::Value> {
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
            let mut r = level_result(&eps);
            r["label"] = json!(lvl.label);
            r["x"] = json!(lvl.x);
            levels.push(r);
        }
        let means: Vec<f64> = levels
            .iter()
            .map(|l| l["mean_return"].as_f64().unwrap_or(f64::NAN))
            .collect();
        out.push(json!({ "name": sweep.name, "x_label": sweep.x_label, "levels": levels, "derived": derived(&means) }));
    }
    Ok(json!(out))
}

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
        let n = outcomes.len().max(1) as f64;
        let recovered: Vec<f64> = outcomes.iter().filter_map(|o| o.recovery_s.map(f64::from)).collect();
        out.push(json!({
            "magnitude": m,
            "episodes": episodes,
            "pushed": outcomes.len(),
            "fell_before_push": fell_before.iter().filter(|f| **f).count(),
            "fall_rate": outcomes.iter().filter(|o| o.fell).count() as f64 / n,
            "recovery_rate": recovered.len() as f64 / n,
            "mean_recovery_s": if recovered.is_empty() { None } else { Some(recovered.iter().sum::<f64>() / recovered.len() as f64) },
            "mean_peak_error": outcomes.iter().map(|o| o.peak_error as f64).sum::<f64>() / n,
            "mean_post_push_return": outcomes.iter().map(|o| o.post_push_return as f64).sum::<f64>() / n,
        }));
    }
    Ok(json!({
        "protocol": {
            "settle_s": round6(protocol.settle_s), "window_s": round6(protocol.window_s),
            "threshold_m_s": round6(protocol.threshold), "hold_s": round6(protocol.hold_s),
        },
        "magnitudes": out,
    }))
}

fn round6(x: f32) -> f64 {
    (f64::from(x) * 1e6).round() / 1e6
}

/// Collects the policy's representation on `cfg` (domain randomization on) for `steps` control
/// steps of `envs` envs — z (DynaMITE), pooled features (Transformer) or h (LSTM) — with the
/// true factor values and episode ids, and analyses it: per factor target a ridge probe (R²,
/// 5 folds grouped by episode) and the KSG mutual information at the episode level (per
/// dimension: its best dimension; and joint), MIG / DCI / SAP over the varying targets (DCI and SAP fitted on even
/// episodes, scored on odd ones), and the geometry of the representation.
pub fn run_representation(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    envs: usize,
    steps: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<serde_json::Value> {
    use evaluator::{disentangle, geometry, mi, probe};
    let mut venv = VecEnv::new(cfg.clone(), envs, seed, 0, threads)?;
    driver.reset(envs);
    let (mut z, mut v, mut groups) = (Vec::new(), Vec::new(), Vec::new());
    let mut dim = 0;
    let mut episode_of = vec![0u64; envs];
    let mut obs = venv.observations();
    for _ in 0..steps {
        let targets = venv.factor_targets();
        let acted = driver.act_full(&obs)?;
        let Some((features, d)) = acted.features.clone() else {
            return Ok(json!({ "skipped": "this model has no representation to analyse (MLP)" }));
        };
        dim = d;
        z.extend(features.iter().map(|&x| f64::from(x)));
        v.extend(targets.iter().map(|&x| f64::from(x)));
        groups.extend((0..envs).map(|e| e as u64 * 1_000_000 + episode_of[e]));
        let step = venv.step(&acted.actions);
        let ended: Vec<bool> = (0..envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
        for (e, done) in ended.iter().enumerate() {
            episode_of[e] += u64::from(*done);
        }
        driver.after_step(&acted.actions, &ended);
        obs = step.obs;
    }
    let n = groups.len();
    let nt = sim::dynamics::N_TARGETS;
    let column = |k: usize| -> Vec<f64> { (0..n).map(|i| v[i * nt + k]).collect() };
    let varying: Vec<usize> = (0..nt)
        .filter(|&k| {
            let c = column(k);
            c.iter().any(|x| (x - c[0]).abs() > 1e-9)
        })
        .collect();
    // KSG needs independent samples with distinct values: consecutive samples of an episode are
    // near-copies with the same factor value (ties make the estimate meaningless), so MI is
    // estimated at the episode level — each episode's mean representation against its factor
    // value, with a 1e-9-relative jitter that breaks ties of discrete factors (the delay).
    let mut episodes: BTreeMap<u64, (Vec<f64>, usize, usize)> = BTreeMap::new();
    for i in 0..n {
        let e = episodes.entry(groups[i]).or_insert_with(|| (vec![0.0; dim], 0, i));
        for (acc, x) in e.0.iter_mut().zip(&z[i * dim..(i + 1) * dim]) {
            *acc += x;
        }
        e.1 += 1;
    }
    let z_ep: Vec<f64> = episodes
        .values()
        .flat_map(|(sum, count, _)| sum.iter().map(move |x| x / *count as f64))
        .collect();
    let first_row: Vec<usize> = episodes.values().map(|(_, _, first)| *first).collect();
    let mut jitter = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x006b_7367);
    let mut per_target = Vec::new();
    for &k in &varying {
        let y = column(k);
        let (r2, alphas) = probe::ridge_probe(&z, dim, &y, &groups, 5, seed);
        let scale = y.iter().fold(0.0f64, |a, b| a.max(b.abs())).max(1e-12);
        let y_ep: Vec<f64> = first_row
            .iter()
            .map(|&i| y[i] + scale * 1e-9 * jitter.random_range(-1.0..1.0))
            .collect();
        let per_dim = mi::per_dimension(&z_ep, dim, &y_ep, 5);
        let best = per_dim.iter().flatten().copied().fold(f64::NEG_INFINITY, f64::max);
        per_target.push(json!({
            "target": sim::dynamics::TARGET_NAMES[k], "ridge_r2": r2, "ridge_alphas": alphas,
            "ksg_mi_best_dim_nats": best, "ksg_mi_joint_nats": mi::ksg(&z_ep, dim, &y_ep, 1, 5),
        }));
    }
    let train: Vec<usize> = (0..n).filter(|&i| groups[i] % 2 == 0).collect();
    let test: Vec<usize> = (0..n).filter(|&i| groups[i] % 2 == 1).collect();
    let m = varying.len();
    let take = |rows: &[usize], src: &[f64], w: usize, cols: Option<&[usize]>| -> Vec<f64> {
        rows.iter()
            .flat_map(|&i| match cols {
                Some(c) => c.iter().map(|&k| src[i * w + k]).collect::<Vec<_>>(),
                None => src[i * w..(i + 1) * w].to_vec(),
            })
            .collect()
    };
    let (z_tr, z_te) = (take(&train, &z, dim, None), take(&test, &z, dim, None));
    let (v_tr, v_te) = (
        take(&train, &v, nt, Some(&varying)),
        take(&test, &v, nt, Some(&varying)),
    );
    let v_all = take(&(0..n).collect::<Vec<_>>(), &v, nt, Some(&varying));
    let disentanglement = if m > 0 && !train.is_empty() && !test.is_empty() {
        let dci = disentangle::dci(&z_tr, &z_te, dim, &v_tr, &v_te, m, 1.0);
        json!({
            "mig": disentangle::mig(&z, dim, &v_all, m, 20),
            "dci_disentanglement": dci.disentanglement, "dci_completeness": dci.completeness,
            "dci_informativeness": dci.informativeness,
            "sap": disentangle::sap(&z_tr, &z_te, dim, &v_tr, &v_te, m),
        })
    } else {
        json!(null)
    };
    let g = geometry::geometry(&z, dim);
    Ok(json!({
        "samples": n, "episodes": groups.iter().collect::<std::collections::BTreeSet<_>>().len(), "dim": dim,
        "targets": per_target, "disentanglement": disentanglement,
        "geometry": {
            "effective_rank": g.effective_rank, "study_rank_ratio": g.study_rank_ratio,
            "participation_ratio": g.participation_ratio, "condition_number": g.condition_number,
        },
    }))
}

/// Runs the policy `steps` control steps on `envs` envs with an optional latent clamp; returns
/// (mean reward per step, falls per 1000 env steps, RMS change of the mean action against the
/// unclamped model on the same inputs, mean latent).
fn intervention_run(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    clamp: Option<&policy::LatentClamp>,
    (envs, steps, seed, threads): (usize, usize, u64, usize),
) -> anyhow::Result<(f64, f64, f64, Vec<f64>)> {
    let mut venv = VecEnv::new(cfg.clone(), envs, seed, 0, threads)?;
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

/// Interventions on DynaMITE's factor subspaces: each subspace in turn is clamped to its mean
/// over an unclamped run (same envs, same seed), and the change in reward per step, in falls
/// and in the mean action (RMS against the unclamped model on the same inputs) is reported.
pub fn run_interventions(
    driver: &mut CheckpointDriver,
    cfg: &SimConfig,
    envs: usize,
    steps: usize,
    seed: u64,
    threads: usize,
) -> anyhow::Result<serde_json::Value> {
    let pc = driver.config().clone();
    if pc.kind != policy::ModelKind::Dynamite || pc.latent != policy::LatentKind::Factorized || !pc.heads_use_latent {
        return Ok(json!({ "skipped": "interventions need DynaMITE heads conditioned on a factorized latent" }));
    }
    let run = (envs, steps, seed, threads);
    let (base_reward, base_falls, _, z_mean) = intervention_run(driver, cfg, None, run)?;
    let names = ["friction", "mass", "motor", "contact", "delay"];
    let mut start = 0;
    let mut rows = Vec::new();
    for (name, &width) in names.iter().zip(&pc.factor_latent_dims) {
        let clamp = policy::LatentClamp {
            start,
            values: z_mean[start..start + width].iter().map(|&x| x as f32).collect(),
        };
        let (reward, falls, action_rms, _) = intervention_run(driver, cfg, Some(&clamp), run)?;
        rows.push(json!({
            "factor": name, "dims": [start, start + width], "reward_per_step": reward,
            "delta_reward_per_step": reward - base_reward, "falls_per_1000_steps": falls,
            "delta_falls_per_1000_steps": falls - base_falls, "action_change_rms": action_rms,
        }));
        start += width;
    }
    Ok(json!({
        "envs": envs, "steps": steps, "baseline_reward_per_step": base_reward,
        "baseline_falls_per_1000_steps": base_falls, "clamped_to": "the subspace's mean over the unclamped run",
        "factors": rows,
    }))
}

/// Markdown tables of a suite result.
pub fn markdown(report: &serde_json::Value) -> String {
    let mut s = String::new();
    let f = |v: &serde_json::Value, p: usize| v.as_f64().map(|x| format!("{x:.p$}")).unwrap_or_else(|| "-".into());
    let _ = writeln!(
        s,
        "# Evaluation suite: {} (policy version {})\n",
        report["checkpoint"].as_str().unwrap_or("?"),
        report["policy_version"]
    );
    if let Some(sweeps) = report["sweeps"].as_array() {
        let _ = writeln!(
            s,
            "## OOD sweeps ({} episodes per level, mean action, eval seed {})\n",
            report["episodes_per_level"], report["seed"]
        );
        for sw in sweeps {
            let _ = writeln!(s, "### {}\n", sw["name"].as_str().unwrap_or("?"));
            let _ = writeln!(
                s,
                "| level | mean return | 95% CI | fall rate | tracking error (m/s) | length |"
            );
            let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: |");
            for l in sw["levels"].as_array().into_iter().flatten() {
                let ci = &l["ci95_return"];
                let _ = writeln!(
                    s,
                    "| {} | {} | [{}, {}] | {} | {} | {} |",
                    l["label"].as_str().unwrap_or("?"),
                    f(&l["mean_return"], 2),
                    f(&ci[0], 2),
                    f(&ci[1], 2),
                    f(&l["fall_rate"], 2),
                    f(&l["tracking_error_xy"], 3),
                    f(&l["mean_length"], 0)
                );
            }
            let d = &sw["derived"];
            let _ = writeln!(
                s,
                "\nsensitivity {} | severe mean {} | worst case {} | degradation {} | retention {}\n",
                f(&d["sensitivity"], 2),
                f(&d["severe_mean"], 2),
                f(&d["worst_case"], 2),
                f(&d["degradation"], 2),
                f(&d["retention"], 3)
            );
        }
    }
    if let Some(rep) = report.get("representation") {
        let _ = writeln!(
            s,
            "## Representation ({} samples, {} episodes, {} dims)\n",
            rep["samples"], rep["episodes"], rep["dim"]
        );
        if let Some(skip) = rep["skipped"].as_str() {
            let _ = writeln!(s, "{skip}\n");
        }
        if let Some(t) = rep["targets"].as_array() {
            let _ = writeln!(
                s,
                "| factor target | ridge R² (5 folds by episode) | KSG MI best dim (nats) | KSG MI joint (nats) |"
            );
            let _ = writeln!(s, "| --- | ---: | ---: | ---: |");
            for r in t {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} |",
                    r["target"].as_str().unwrap_or("?"),
                    f(&r["ridge_r2"], 3),
                    f(&r["ksg_mi_best_dim_nats"], 3),
                    f(&r["ksg_mi_joint_nats"], 3)
                );
            }
            let d = &rep["disentanglement"];
            let g = &rep["geometry"];
            let _ = writeln!(
                s,
                "\nMIG {} | DCI D {} C {} I {} | SAP {} | effective rank {} | (Σσ)²/Σσ² {} | participation ratio {} | condition number {}\n",
                f(&d["mig"], 3),
                f(&d["dci_disentanglement"], 3),
                f(&d["dci_completeness"], 3),
                f(&d["dci_informativeness"], 3),
                f(&d["sap"], 3),
                f(&g["effective_rank"], 2),
                f(&g["study_rank_ratio"], 2),
                f(&g["participation_ratio"], 2),
                f(&g["condition_number"], 1)
            );
        }
    }
    if let Some(iv) = report.get("interventions") {
        let _ = writeln!(s, "## Interventions (each factor subspace clamped to its mean)\n");
        if let Some(skip) = iv["skipped"].as_str() {
            let _ = writeln!(s, "{skip}\n");
        } else {
            let _ = writeln!(
                s,
                "baseline: reward per step {} | falls per 1000 env steps {}\n",
                f(&iv["baseline_reward_per_step"], 4),
                f(&iv["baseline_falls_per_1000_steps"], 2)
            );
            let _ = writeln!(
                s,
                "| factor subspace | Δ reward per step | Δ falls per 1000 steps | action change (RMS) |"
            );
            let _ = writeln!(s, "| --- | ---: | ---: | ---: |");
            for r in iv["factors"].as_array().into_iter().flatten() {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} | {} |",
                    r["factor"].as_str().unwrap_or("?"),
                    f(&r["delta_reward_per_step"], 4),
                    f(&r["delta_falls_per_1000_steps"], 2),
                    f(&r["action_change_rms"], 4)
                );
            }
            let _ = writeln!(s);
        }
    }
    if let Some(push) = report["push_recovery"]["magnitudes"].as_array() {
        let p = &report["push_recovery"]["protocol"];
        let _ = writeln!(
            s,
            "## Push recovery (walk {} s, one push, {} s window; recovered = error < {} m/s for {} s; a fall is a failure)\n",
            p["settle_s"], p["window_s"], p["threshold_m_s"], p["hold_s"]
        );
        let _ = writeln!(
            s,
            "| push (m/s) | pushed | fall rate | recovery rate | mean recovery (s) | peak error (m/s) | post-push return |"
        );
        let _ = writeln!(s, "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
        for m in push {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} |",
                m["magnitude"],
                m["pushed"],
                f(&m["fall_rate"], 2),
                f(&m["recovery_rate"], 2),
                f(&m["mean_recovery_s"], 2),
                f(&m["mean_peak_error"], 2),
                f(&m["mean_post_push_return"], 2)
            );
        }
    }
    s
}

/// Registers the embedded font with the plotting backend (once).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            tracing::warn!("the embedded font could not be loaded: plots will have no text");
        }
    });
}

/// Plots every sweep's mean return (95 % CI bars) and fall rate per level, one panel each.
pub fn plot_sweeps(report: &serde_json::Value, path: &Path) -> anyhow::Result<()> {
    register_font();
    let sweeps = report["sweeps"].as_array().cloned().unwrap_or_default();
    let root = BitMapBackend::new(path, (1500, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 3));
    for (panel, sw) in panels.iter().zip(&sweeps) {
        let levels = sw["levels"].as_array().cloned().unwrap_or_default();
        let pts: Vec<(f64, f64, f64, f64, f64)> = levels
            .iter()
            .filter_map(|l| {
                Some((
                    l["x"].as_f64()?,
                    l["mean_return"].as_f64()?,
                    l["ci95_return"][0].as_f64()?,
                    l["ci95_return"][1].as_f64()?,
                    l["fall_rate"].as_f64()?,
                ))
            })
            .collect();
        if pts.is_empty() {
            continue;
        }
        let (xmin, xmax) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
        let (ymin, ymax) = pts
            .iter()
            .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.2), a.1.max(p.3)));
        let pad = ((ymax - ymin) * 0.1).max(1e-3);
        let mut chart = ChartBuilder::on(panel)
            .caption(sw["name"].as_str().unwrap_or("?"), ("sans-serif", 22))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .right_y_label_area_size(45)
            .build_cartesian_2d(
                xmin - 0.05 * (xmax - xmin + 1e-9)..xmax + 0.05 * (xmax - xmin + 1e-9),
                ymin - pad..ymax + pad,
            )?
            .set_secondary_coord(xmin..xmax, 0.0..1.0);
        chart
            .configure_mesh()
            .x_desc(sw["x_label"].as_str().unwrap_or(""))
            .y_desc("mean return")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart
            .configure_secondary_axes()
            .y_desc("fall rate")
            .label_style(("sans-serif", 14))
            .draw()?;
        chart.draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), BLUE.stroke_width(2)))?;
        chart.draw_series(
            pts.iter()
                .map(|p| PathElement::new(vec![(p.0, p.2), (p.0, p.3)], BLUE.stroke_width(2))),
        )?;
        chart.draw_series(pts.iter().map(|p| Circle::new((p.0, p.1), 4, BLUE.filled())))?;
        chart.draw_secondary_series(LineSeries::new(pts.iter().map(|p| (p.0, p.4)), RED.stroke_width(2)))?;
    }
    root.present()?;
    Ok(())
}

/// Plots push recovery: fall rate and recovery rate against push magnitude.
pub fn plot_push(report: &serde_json::Value, path: &Path) -> anyhow::Result<()> {
    register_font();
    let rows = report["push_recovery"]["magnitudes"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let pts: Vec<(f64, f64, f64)> = rows
        .iter()
        .filter_map(|m| {
            Some((
                m["magnitude"].as_f64()?,
                m["fall_rate"].as_f64()?,
                m["recovery_rate"].as_f64()?,
            ))
        })
        .collect();
    if pts.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let xmax = pts.iter().map(|p| p.0).fold(0.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption("push recovery", ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..xmax * 1.05, 0.0..1.05)?;
    chart
        .configure_mesh()
        .x_desc("push magnitude (m/s)")
        .y_desc("fraction of pushed episodes")
        .label_style(("sans-serif", 15))
        .draw()?;
    chart
        .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.2)), BLUE.stroke_width(3)))?
        .label("recovered")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(pts.iter().map(|p| (p.0, p.1)), RED.stroke_width(3)))?
        .label("fell (failure)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    root.present()?;
    Ok(())
}

/// Runs the chosen suites on a checkpoint and writes JSON, Markdown and plots to `out`.
#[allow(clippy::too_many_arguments)]
pub fn run_suite(
    driver: &mut CheckpointDriver,
    task: SimConfig,
    suite: &str,
    episodes: usize,
    seed: u64,
    threads: usize,
    checkpoint: &str,
    out: &Path,
) -> anyhow::Result<serde_json::Value> {
    let cfg = crate::eval::in_distribution(task.clone());
    std::fs::create_dir_all(out)?;
    let t0 = Instant::now();
    let mut report = json!({
        "checkpoint": checkpoint, "policy_version": driver.policy_version(),
        "episodes_per_level": episodes, "seed": seed,
    });
    let mut total_episodes = 0usize;
    if suite == "sweeps" || suite == "all" {
        report["sweeps"] = run_sweeps(driver, &cfg, episodes, seed, threads)?;
        total_episodes += study_sweeps().iter().map(|s| s.levels.len()).sum::<usize>() * episodes;
    }
    if suite == "push" || suite == "all" {
        let magnitudes = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0];
        report["push_recovery"] = run_push_recovery(
            driver,
            &cfg,
            &magnitudes,
            episodes,
            seed,
            threads,
            PushProtocol::default(),
        )?;
        total_episodes += magnitudes.len() * episodes;
    }
    if suite == "representation" {
        // Randomized dynamics (the factors must vary), the run's own command distribution, no
        // observation noise and no pushes.
        let mut rcfg = task.clone();
        rcfg.task.observation.noise = false;
        rcfg.task.pushes.enabled = false;
        report["representation"] = run_representation(driver, &rcfg, 32, 400, seed, threads)?;
        report["interventions"] = run_interventions(driver, &rcfg, 32, 400, seed, threads)?;
    }
    let wall = t0.elapsed().as_secs_f64();
    report["wall_s"] = json!(wall);
    report["episodes_total"] = json!(total_episodes);
    report["seconds_per_1000_episodes"] = if total_episodes > 0 {
        json!(wall / total_episodes as f64 * 1000.0)
    } else {
        json!(null)
    };
    std::fs::write(out.join("suite.json"), serde_json::to_vec_pretty(&report)?)?;
    std::fs::write(out.join("suite.md"), markdown(&report))?;
    if report.get("sweeps").is_some() {
        plot_sweeps(&report, &out.join("sweeps.png"))?;
    }
    if report.get("push_recovery").is_some() {
        plot_push(&report, &out.join("push_recovery.png"))?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fall_is_a_failure_never_a_recovery() {
        // The error drops below the threshold and stays there, then the robot falls.
        let errors = [2.0, 1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1];
        let rewards = [0.1; 9];
        let fell = score_push(&errors, &rewards, true, 0.3, 2, 0.02);
        assert!(fell.fell && fell.recovery_s.is_none());
        let ok = score_push(&errors, &rewards[..8], false, 0.3, 2, 0.02);
        assert!(!ok.fell);
        assert_eq!(ok.recovery_s, Some(2.0 * 0.02));
        assert_eq!(ok.peak_error, 2.0);
    }

    #[test]
    fn recovery_needs_the_whole_hold_period() {
        let errors = [0.1, 0.5, 0.1, 0.1, 0.5, 0.1, 0.1, 0.1];
        let out = score_push(&errors, &[0.0; 8], false, 0.3, 3, 0.02);
        assert_eq!(out.recovery_s, Some(5.0 * 0.02));
        let never = score_push(&[0.1, 0.5, 0.1, 0.5], &[0.0; 4], false, 0.3, 2, 0.02);
        assert_eq!(never.recovery_s, None);
    }

    #[test]
    fn derived_metrics_of_a_sweep() {
        let d = derived(&[10.0, 8.0, 6.0, 3.0, 1.0]);
        assert_eq!(d["sensitivity"], 9.0);
        assert_eq!(d["severe_mean"], 2.0);
        assert_eq!(d["worst_case"], 1.0);
        assert_eq!(d["degradation"], 8.0);
        assert_eq!(d["retention"], 0.2);
    }

    #[test]
    fn every_sweep_pins_its_factor_and_starts_from_the_reference() {
        let sweeps = study_sweeps();
        let names: Vec<&str> = sweeps.iter().map(|s| s.name).collect();
        assert_eq!(
            names,
            [
                "friction",
                "push",
                "action_delay",
                "action_delay_unseen",
                "motor_strength",
                "combined_shift"
            ]
        );
        for s in &sweeps {
            assert!(s.levels.len() >= 5, "{}", s.name);
        }
        assert_eq!(sweeps[0].levels[4].pins.friction, Some(0.1));
        assert_eq!(sweeps[3].levels[4].pins.delay_steps, Some(10));
        assert_eq!(sweeps[4].levels[4].pins.motor_strength, Some(0.6));
        assert_eq!(sweeps[1].levels[0].push, None);
        assert_eq!(sweeps[5].levels[4].push, Some((5.0, 8.0)));
    }
}
