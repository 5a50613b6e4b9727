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
//!   DynaMITE factor subspace to its mean, and to its mean at either end of its parameter's range.
//!
//! Results go to `<out>/suite.json`, `<out>/suite.md` and figures as `<out>/*.png` and `*.svg`.

pub mod figures;
mod interventions;
mod plot;
mod push;
mod representation;
mod sweeps;

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use actor::CheckpointDriver;
use serde::{Deserialize, Serialize};
use sim::SimConfig;

pub use interventions::{
    ClampedRun, FactorIntervention, Interventions, InterventionsResult, LevelClamp, run_interventions,
};
pub use plot::{plot_push, plot_sweeps};
pub use push::{MagnitudeRow, ProtocolReport, PushProtocol, PushRecovery, run_push_recovery};
pub use representation::{
    Correlation, Disentanglement, GeometryReport, NullTest, Representation, RepresentationResult, Skipped, TargetNulls,
    TargetResult, run_representation,
};
pub use sweeps::{Derived, LevelResult, SweepResult, run_sweeps, study_sweeps};

/// A suite's result (`suite.json`): which checkpoint, how it was run, and the parts run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteReport {
    /// The checkpoint evaluated (its stem, or `vNNNNNN` in the evaluator service).
    pub checkpoint: String,
    /// Its policy version.
    pub policy_version: u64,
    /// Episodes per sweep level and push magnitude.
    pub episodes_per_level: usize,
    /// Evaluation seed.
    pub seed: u64,
    /// The OOD sweeps (suites `sweeps`, `all`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweeps: Option<Vec<SweepResult>>,
    /// Push recovery (suites `push`, `all`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub push_recovery: Option<PushRecovery>,
    /// The representation analyses (suite `representation`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub representation: Option<RepresentationResult>,
    /// The interventions (suite `representation`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interventions: Option<InterventionsResult>,
    /// Wall time of the suite, s.
    pub wall_s: f64,
    /// Episodes of the sweeps and push recovery.
    pub episodes_total: usize,
    /// Their cost (`None` without such episodes).
    pub seconds_per_1000_episodes: Option<f64>,
}

impl SuiteReport {
    /// A report of `checkpoint` (policy version `policy_version`) with no part run yet.
    pub fn new(checkpoint: &str, policy_version: u64, episodes_per_level: usize, seed: u64) -> Self {
        Self {
            checkpoint: checkpoint.into(),
            policy_version,
            episodes_per_level,
            seed,
            sweeps: None,
            push_recovery: None,
            representation: None,
            interventions: None,
            wall_s: 0.0,
            episodes_total: 0,
            seconds_per_1000_episodes: None,
        }
    }
}

fn round6(x: f32) -> f64 {
    (f64::from(x) * 1e6).round() / 1e6
}

/// A table cell: `x` with `places` decimals, `-` when it is not a number. A value that rounds
/// to zero prints without a sign ("-0.0000" reads as a measured loss).
pub fn fixed(x: f64, places: usize) -> String {
    if !x.is_finite() {
        return "-".into();
    }
    let text = format!("{x:.places$}");
    match text.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => text,
    }
}

/// [`fixed`] of an optional value (`-` when absent).
pub fn fixed_opt(x: Option<f64>, places: usize) -> String {
    fixed(x.unwrap_or(f64::NAN), places)
}

/// A number as JSON writes it (`1.0`, `0.5`), for settings quoted in a heading.
pub fn json_number(x: f64) -> String {
    serde_json::Value::from(x).to_string()
}

/// The sweeps' tables.
fn sweeps_markdown(s: &mut String, report: &SuiteReport, sweeps: &[SweepResult]) {
    let f = fixed_opt;
    let _ = writeln!(
        s,
        "## OOD sweeps ({} episodes per level, mean action, eval seed {})\n",
        report.episodes_per_level, report.seed
    );
    for sw in sweeps {
        let _ = writeln!(s, "### {}\n", sw.name);
        let _ = writeln!(
            s,
            "| level | mean return | 95% CI | fall rate | tracking error (m/s) | length |"
        );
        let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: |");
        for l in &sw.levels {
            let ci = l.ci95_return;
            let _ = writeln!(
                s,
                "| {} | {} | [{}, {}] | {} | {} | {} |",
                l.label,
                f(l.mean_return, 2),
                f(ci.map(|c| c[0]), 2),
                f(ci.map(|c| c[1]), 2),
                fixed(l.fall_rate, 2),
                f(l.tracking_error_xy, 3),
                fixed(l.mean_length, 0)
            );
        }
        let d = &sw.derived;
        let _ = writeln!(
            s,
            "\nsensitivity {} | severe mean {} | worst case {} | degradation {} | retention {}\n",
            f(d.sensitivity, 2),
            f(d.severe_mean, 2),
            f(d.worst_case, 2),
            f(d.degradation, 2),
            f(d.retention, 3)
        );
    }
}

/// The representation's tables.
fn representation_markdown(s: &mut String, rep: &RepresentationResult) {
    let f = fixed;
    let Some(rep) = rep.analysed() else {
        // The heading's counts are those of a result without them.
        let _ = writeln!(s, "## Representation (null samples, null episodes, null dims)\n");
        if let RepresentationResult::Skipped(skip) = rep {
            let _ = writeln!(s, "{}\n", skip.skipped);
        }
        return;
    };
    let _ = writeln!(
        s,
        "## Representation ({} samples, {} episodes, {} dims)\n",
        rep.samples, rep.episodes, rep.dim
    );
    let _ = writeln!(
        s,
        "Each figure with its permutation null (factor values shuffled across episodes, {} \
         permutations): `observed (null 95th percentile, p)`; compare codes of different widths by \
         their distance to their own null.\n",
        rep.permutations
    );
    let _ = writeln!(
        s,
        "| factor target | ridge R² (5 folds by episode) | KSG MI best dim (nats) | KSG MI joint (nats) |"
    );
    let _ = writeln!(s, "| --- | ---: | ---: | ---: |");
    let with_null = |x: f64, null: Option<&NullTest>| match null {
        Some(n) => format!("{} ({}, p {})", f(x, 3), fixed_opt(n.null_q95, 3), f(n.p, 2)),
        None => f(x, 3),
    };
    for r in &rep.targets {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} |",
            r.target,
            with_null(r.ridge_r2, Some(&r.null.ridge_r2)),
            with_null(r.ksg_mi_best_dim_nats, Some(&r.null.ksg_mi_best_dim_nats)),
            with_null(
                r.ksg_mi_joint_nats.unwrap_or(f64::NAN),
                r.null.ksg_mi_joint_nats.as_ref()
            )
        );
    }
    let d = rep.disentanglement;
    let g = &rep.geometry;
    let of = |x: fn(&Disentanglement) -> f64| d.as_ref().map_or(f64::NAN, x);
    let _ = writeln!(
        s,
        "\nMIG {} (episode level; null 95th percentile {}, p {}) | DCI D {} C {} I {} | SAP {} | effective rank {} | (Σσ)²/Σσ² {} | participation ratio {} | condition number {}\n",
        f(of(|d| d.mig), 3),
        fixed_opt(d.and_then(|d| d.mig_null.null_q95), 3),
        f(of(|d| d.mig_null.p), 2),
        f(of(|d| d.dci_disentanglement), 3),
        f(of(|d| d.dci_completeness), 3),
        f(of(|d| d.dci_informativeness), 3),
        f(of(|d| d.sap), 3),
        f(g.effective_rank, 2),
        f(g.study_rank_ratio, 2),
        f(g.participation_ratio, 2),
        f(g.condition_number, 1)
    );
}

/// The interventions' table.
fn interventions_markdown(s: &mut String, iv: &InterventionsResult) {
    let f = fixed;
    let _ = writeln!(
        s,
        "## Interventions (each factor subspace clamped to its mean, or to its mean at one end of its parameter's range)\n"
    );
    let iv = match iv {
        InterventionsResult::Skipped(skip) => {
            let _ = writeln!(s, "{}\n", skip.skipped);
            return;
        }
        InterventionsResult::Run(iv) => iv,
    };
    let _ = writeln!(
        s,
        "baseline: reward per step {} | falls per 1000 env steps {}\n",
        f(iv.baseline_reward_per_step, 4),
        f(iv.baseline_falls_per_1000_steps, 2)
    );
    let _ = writeln!(
        s,
        "| factor subspace | clamped to | latent shift (RMS) | Δ reward per step | Δ falls per 1000 steps | action change (RMS) |"
    );
    let _ = writeln!(s, "| --- | --- | ---: | ---: | ---: | ---: |");
    for r in &iv.factors {
        let mut row = |to: String, shift: Option<f64>, v: &ClampedRun| {
            let _ = writeln!(
                s,
                "| {} | {to} | {} | {} | {} | {} |",
                r.factor,
                fixed_opt(shift, 4),
                f(v.delta_reward_per_step, 4),
                f(v.delta_falls_per_1000_steps, 2),
                f(v.action_change_rms, 4)
            );
        };
        row("its mean".into(), None, &r.to_mean);
        for lv in &r.clamped_to_level_means {
            let to = format!("its mean at {} = {}", lv.parameter, f(lv.pinned_at, 2));
            row(to, Some(lv.latent_shift_rms), &lv.run);
        }
    }
    let _ = writeln!(s);
}

/// The push-recovery table.
fn push_markdown(s: &mut String, push: &PushRecovery) {
    let f = fixed_opt;
    let p = &push.protocol;
    let n = json_number;
    let _ = writeln!(
        s,
        "## Push recovery (walk {} s, one push, {} s window; recovered = error within the episode's \
         own mean error over the {} s before the push + {} m/s, held {} s, starting within {} s; a fall \
         is a failure)\n",
        n(p.settle_s),
        n(p.window_s),
        n(p.baseline_s),
        n(p.margin_m_s),
        n(p.hold_s),
        n(p.return_within_s)
    );
    let _ = writeln!(
        s,
        "| push (m/s) | pushed | fall rate | recovery rate | mean recovery (s) | peak error (m/s) | post-push return |"
    );
    let _ = writeln!(s, "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for m in &push.magnitudes {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            n(m.magnitude),
            m.pushed,
            f(m.fall_rate, 2),
            f(m.recovery_rate, 2),
            f(m.mean_recovery_s, 2),
            f(m.mean_peak_error, 2),
            f(m.mean_post_push_return, 2)
        );
    }
}

/// Markdown tables of a suite result.
pub fn markdown(report: &SuiteReport) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Evaluation suite: {} (policy version {})\n",
        report.checkpoint, report.policy_version
    );
    if let Some(sweeps) = &report.sweeps {
        sweeps_markdown(&mut s, report, sweeps);
    }
    if let Some(rep) = &report.representation {
        representation_markdown(&mut s, rep);
    }
    if let Some(iv) = &report.interventions {
        interventions_markdown(&mut s, iv);
    }
    if let Some(push) = &report.push_recovery {
        push_markdown(&mut s, push);
    }
    s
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
) -> anyhow::Result<SuiteReport> {
    let cfg = crate::protocol::in_distribution(task.clone());
    std::fs::create_dir_all(out)?;
    let t0 = Instant::now();
    let mut report = SuiteReport::new(checkpoint, driver.policy_version(), episodes, seed);
    let mut total_episodes = 0usize;
    if suite == "sweeps" || suite == "all" {
        report.sweeps = Some(run_sweeps(driver, &cfg, episodes, seed, threads)?);
        total_episodes += study_sweeps().iter().map(|s| s.levels.len()).sum::<usize>() * episodes;
    }
    if suite == "push" || suite == "all" {
        let magnitudes = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0];
        report.push_recovery = Some(run_push_recovery(
            driver,
            &cfg,
            &magnitudes,
            episodes,
            seed,
            threads,
            PushProtocol::default(),
        )?);
        total_episodes += magnitudes.len() * episodes;
    }
    if suite == "representation" {
        // Randomized dynamics (the factors must vary), the run's own command distribution, no
        // observation noise and no pushes.
        let mut rcfg = task.clone();
        rcfg.task.observation.noise = false;
        rcfg.task.pushes.enabled = false;
        let collection = out.join("latents.safetensors");
        // 64 envs x 800 steps, reset every 100 steps (2 s): 512 episodes of independent factor
        // draws for the episode-level figures.
        let collect = representation::Collection {
            envs: 64,
            steps: 800,
            window: 100,
            permutations: 19,
            seed,
            threads,
        };
        report.representation = Some(run_representation(driver, &rcfg, collect, Some(&collection))?);
        report.interventions = Some(run_interventions(driver, &rcfg, 32, 400, seed, threads)?);
    }
    let wall = t0.elapsed().as_secs_f64();
    report.wall_s = wall;
    report.episodes_total = total_episodes;
    report.seconds_per_1000_episodes = (total_episodes > 0).then(|| wall / total_episodes as f64 * 1000.0);
    std::fs::write(out.join("suite.json"), spec::json::pretty(&report))?;
    std::fs::write(out.join("suite.md"), markdown(&report))?;
    if let Some(sweeps) = &report.sweeps {
        plot_sweeps(sweeps, &out.join("sweeps"))?;
    }
    if let Some(push) = &report.push_recovery {
        plot_push(push, &out.join("push_recovery"))?;
    }
    if let Some(rep) = report.representation.as_ref().and_then(RepresentationResult::analysed) {
        figures::latent_heatmap(&rep.latent_target_correlation, &out.join("latent_correlation"))?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::push::{magnitude_summary, score_push};
    use super::sweeps::derived;
    use super::*;

    fn rule(hold: usize, latest_start: usize) -> super::push::RecoveryRule {
        super::push::RecoveryRule {
            margin: 0.1,
            hold,
            latest_start,
            dt: 0.02,
        }
    }

    #[test]
    fn a_fall_is_a_failure_never_a_recovery() {
        // The error drops back to the baseline and stays there, then the robot falls.
        let pre = [0.2; 5];
        let errors = [2.0, 1.0, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2];
        let rewards = [0.1; 9];
        let fell = score_push(&pre, &errors, &rewards, true, rule(2, 10));
        assert!(fell.fell && fell.recovery_s.is_none());
        let ok = score_push(&pre, &errors, &rewards[..8], false, rule(2, 10));
        assert!(!ok.fell);
        assert_eq!(ok.recovery_s, Some(2.0 * 0.02));
        assert_eq!(ok.peak_error, 2.0);
    }

    /// A policy that tracks at 0.75 m/s before the push recovers when it is back near 0.75,
    /// which an absolute 0.3 m/s threshold would never grant; one that tracked at 0.1 must get
    /// back below 0.2.
    #[test]
    fn recovery_is_judged_against_the_episodes_own_pre_push_error() {
        let after = [1.5, 1.0, 0.8, 0.8, 0.8, 0.8];
        let poor = score_push(&[0.75; 10], &after, &[0.0; 6], false, rule(3, 10));
        assert!((poor.threshold - 0.85).abs() < 1e-6);
        assert_eq!(poor.recovery_s, Some(2.0 * 0.02));
        let good = score_push(&[0.1; 10], &after, &[0.0; 6], false, rule(3, 10));
        assert_eq!(good.recovery_s, None, "0.8 is far from its own 0.1");
    }

    #[test]
    fn recovery_must_start_within_the_deadline() {
        let errors = [0.9, 0.9, 0.9, 0.1, 0.1, 0.1];
        let late = score_push(&[0.1], &errors, &[0.0; 6], false, rule(3, 2));
        assert_eq!(late.recovery_s, None, "back at step 3, after the deadline of 2");
        let on_time = score_push(&[0.1], &errors, &[0.0; 6], false, rule(3, 3));
        assert_eq!(on_time.recovery_s, Some(3.0 * 0.02));
    }

    #[test]
    fn rates_are_over_the_pushed_episodes_and_absent_when_none_was_pushed() {
        // Every episode fell before the push: no rate at all, not a recovery or fall rate of 0.
        let none = magnitude_summary(2.0, 6, 6, &[]);
        assert_eq!(none.pushed, 0);
        assert_eq!(none.fell_before_push, 6);
        for (key, rate) in [
            ("fall_rate", none.fall_rate),
            ("recovery_rate", none.recovery_rate),
            ("mean_recovery_s", none.mean_recovery_s),
            ("mean_peak_error", none.mean_peak_error),
        ] {
            assert!(rate.is_none(), "{key}: {rate:?}");
        }
        // Two of six stood until the push: one recovered in 0.02 s, one fell.
        let recovered = score_push(&[0.2], &[0.5, 0.1, 0.1], &[0.1; 3], false, rule(2, 10));
        let fell = score_push(&[0.2], &[0.5, 0.9], &[0.1; 2], true, rule(2, 10));
        let two = magnitude_summary(2.0, 6, 4, &[recovered, fell]);
        assert_eq!(two.pushed, 2);
        assert_eq!(two.fall_rate, Some(0.5));
        assert_eq!(two.recovery_rate, Some(0.5));
        assert!((two.mean_recovery_s.expect("a recovery time") - 0.02).abs() < 1e-6);
        assert!((two.mean_peak_error.expect("a peak error") - 0.7).abs() < 1e-6);
    }

    #[test]
    fn recovery_needs_the_whole_hold_period() {
        let errors = [0.1, 0.5, 0.1, 0.1, 0.5, 0.1, 0.1, 0.1];
        let out = score_push(&[0.2], &errors, &[0.0; 8], false, rule(3, 10));
        assert_eq!(out.recovery_s, Some(5.0 * 0.02));
        let never = score_push(&[0.2], &[0.1, 0.5, 0.1, 0.5], &[0.0; 4], false, rule(2, 10));
        assert_eq!(never.recovery_s, None);
    }

    #[test]
    fn derived_metrics_of_a_sweep() {
        let d = derived(&[10.0, 8.0, 6.0, 3.0, 1.0]);
        assert_eq!(d.sensitivity, Some(9.0));
        assert_eq!(d.severe_mean, Some(2.0));
        assert_eq!(d.worst_case, Some(1.0));
        assert_eq!(d.degradation, Some(8.0));
        assert_eq!(d.retention, Some(0.2));
    }

    #[test]
    fn level_interventions_pin_each_subspaces_parameter_at_both_ends_of_its_range() {
        let mut cfg = SimConfig::default();
        cfg.task.randomization.friction = [0.3, 2.0];
        cfg.task.randomization.delay_steps = [0, 3];
        let levels = super::interventions::factor_level_pins(&cfg);
        let names: Vec<&str> = levels.iter().map(|(n, _)| *n).collect();
        assert_eq!(
            names,
            [
                "friction",
                "added_mass",
                "motor_strength",
                "contact_stiffness_hz",
                "delay_steps"
            ]
        );
        let [(low, low_pins), (high, high_pins)] = levels[0].1;
        assert_eq!((low, high), (0.3f32 as f64, 2.0));
        assert_eq!(low_pins.friction, Some(0.3));
        assert_eq!(high_pins.friction, Some(2.0));
        // Only the subspace's own parameter is pinned.
        assert_eq!(low_pins.motor_strength, None);
        assert_eq!(low_pins.delay_steps, None);
        assert_eq!(levels[4].1[1].1.delay_steps, Some(3));
        assert_eq!(levels[4].1[1].1.friction, None);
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
