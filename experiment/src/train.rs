//! Single-process PPO (`dynamite train`): env batch + policy + update, no bus, with a progress
//! bar, per-iteration JSONL metrics and periodic checkpoints. The same [`Collector`] and
//! [`Trainer`] run in the actor and learner services.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::Collector;
use anyhow::Context;
use learner::metrics::{EpisodeAgg, IterationMetrics, metrics_line};
use learner::{Trainer, TrainerSetup};
use serde_json::json;
use sim::EpisodeSummary;

use spec::RunConfig;

/// A training run: its configuration, its name (directory `runs/<name>`), and whether it
/// continues from its newest checkpoint.
#[derive(Debug, Clone)]
pub struct TrainRun {
    /// Presets and overrides of the run's configuration.
    pub layers: spec::Layers,
    /// The directory holding run directories (`runs`).
    pub runs_dir: PathBuf,
    /// Run name (directory `<runs_dir>/<name>`).
    pub run: String,
    /// Continue the run from its latest checkpoint: weights, normalizer, optimizer moments,
    /// learning rate, iteration, env steps, RNG streams and the envs' full state, so the next
    /// iteration is bitwise the one an uninterrupted run computes. The resolved configuration
    /// must equal the run's `config.toml`.
    pub resume: bool,
    /// The build recorded in every metrics line (commit, `-dirty` with local changes).
    pub build: String,
}

/// Adds an episode that ended in this process's envs to the iteration's statistics.
pub fn add_episode(agg: &mut EpisodeAgg, ep: &EpisodeSummary) {
    agg.add_parts(
        ep.total_reward,
        ep.length,
        ep.reason.is_termination(),
        ep.reason == sim::EndReason::Diverged,
        ep.tracking_error_xy,
        ep.terms.iter().map(|(k, v)| (k.as_str(), *v)),
    );
}

/// The file beside checkpoint `stem` that holds the collector's (envs') state for exact resume.
pub fn collector_state_path(stem: &Path) -> PathBuf {
    stem.with_extension("envs")
}

/// Removes the env states of checkpoints older than `newest` (~40 kB per env each; a resume
/// always starts from the newest complete checkpoint).
fn prune_collector_states(ckpt: &Path, newest: &Path) {
    let keep = collector_state_path(newest);
    let Ok(entries) = std::fs::read_dir(ckpt) else { return };
    for path in entries.flatten().map(|e| e.path()) {
        if path.extension().is_some_and(|e| e == "envs")
            && path != keep
            && let Err(e) = std::fs::remove_file(&path)
        {
            tracing::warn!("could not remove {}: {e}", path.display());
        }
    }
}

/// Runs training.
pub fn run(args: &TrainRun) -> anyhow::Result<()> {
    let cfg = args.layers.resolve_run()?;
    let dir = spec::run_dir(&args.runs_dir, &args.run)?;
    let sim_id = args.layers.sim_identity();
    let setup = TrainerSetup::for_run(&cfg, &sim_id);
    let mut collector = Collector::new(
        cfg.sim.clone(),
        &cfg.model,
        cfg.ppo.n_envs,
        cfg.ppo.rollout_len,
        cfg.train.seed,
        0,
        cfg.train.sim_threads,
    )?;
    let mut randomization_scale = cfg.sim.task.randomization_curriculum.initial_scale();
    let trainer = if args.resume {
        let learner::trainer::Resumed { trainer, extra, stem } = learner::trainer::resume_run(&cfg, &dir, setup)?;
        if let Some(scale) = learner::trainer::saved_randomization_scale(&extra) {
            randomization_scale = scale;
        }
        let envs = collector_state_path(&stem);
        if envs.exists() {
            let bytes = std::fs::read(&envs).with_context(|| format!("reading {}", envs.display()))?;
            check_envs_crc32(&extra, &bytes).with_context(|| format!("restoring {}", envs.display()))?;
            collector
                .restore_state(&bytes)
                .with_context(|| format!("restoring {}", envs.display()))?;
        } else if let Some(rngs) = extra.get("action_rngs") {
            // A checkpoint from before env states were saved: same action streams, fresh envs.
            tracing::warn!(
                "{} has no env state: the envs restart from fresh episodes",
                stem.display()
            );
            collector.set_rngs(serde_json::from_value(rngs.clone()).context("the checkpoint's action streams")?)?;
        }
        trainer
    } else {
        learner::trainer::start_run(&cfg, &dir, setup)?
    };
    train(&cfg, &dir, trainer, collector, randomization_scale, &args.build)
}

/// Checks the env state's bytes against the CRC-32 its checkpoint recorded (checkpoints written
/// before it was recorded carry none and restore unverified).
fn check_envs_crc32(extra: &serde_json::Value, bytes: &[u8]) -> anyhow::Result<()> {
    match extra.get("envs_crc32").and_then(serde_json::Value::as_u64) {
        Some(expected) if u64::from(policy::checkpoint::crc32(bytes)) != expected => anyhow::bail!(
            "the CRC-32 is {:08x}, the training state says {expected:08x}: the file is corrupt",
            policy::checkpoint::crc32(bytes)
        ),
        _ => Ok(()),
    }
}

/// A progress bar over iterations.
pub fn progress_bar(len: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar
}

/// The progress bar's message for a metrics line.
pub fn progress_message(line: &IterationMetrics) -> String {
    let f = |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$}")).unwrap_or_else(|| "-".into());
    format!(
        "ret {} len {} | {:.0} steps/s | kl {:.4} lr {:.1e}",
        f(line.episode.mean_return, 2),
        f(line.episode.length, 0),
        line.env_steps_per_s,
        line.loss.kl,
        line.loss.learning_rate,
    )
}

/// Runs iterations until the budget is spent. `randomization_scale` is the randomization
/// curriculum's scale for the first of them (saved with every checkpoint).
fn train(
    cfg: &RunConfig,
    dir: &Path,
    mut trainer: Trainer,
    mut collector: Collector,
    mut randomization_scale: f32,
    build: &str,
) -> anyhow::Result<()> {
    let first_iteration = trainer.iteration() + 1;
    // A resumed run appends to the metrics of the iterations before it.
    if first_iteration > 1 {
        learner::metrics::set_aside_metrics_after(&dir.join("metrics.jsonl"), first_iteration)?;
    }
    let metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(first_iteration > 1)
        .write(true)
        .truncate(first_iteration == 1)
        .open(dir.join("metrics.jsonl"))?;
    let mut metrics = std::io::BufWriter::new(metrics_file);
    let bar = progress_bar(cfg.train.iterations);
    bar.set_position(first_iteration - 1);
    let start = Instant::now();
    for iteration in first_iteration..=cfg.train.iterations {
        let t_iter = Instant::now();
        // The normalizer starts as the identity and learns from each iteration's raw observations
        // after that iteration: stats from the reset states alone (zero joint velocities) would
        // blow up the inputs of the first rollout.
        let frozen = trainer.normalizer().clone();
        collector.set_randomization_scale(randomization_scale);
        let late_pushes = cfg.sim.task.pushes.late_at(trainer.env_steps());
        collector.set_late_pushes(late_pushes);
        let rollout = collector.collect(trainer.model(), &frozen)?;
        let mut agg = EpisodeAgg::default();
        for (_, ep) in &rollout.episodes {
            add_episode(&mut agg, ep);
        }
        let report = trainer.update(&rollout.storage, &rollout.last_values, randomization_scale)?;
        let mut line = metrics_line(
            &trainer,
            &report,
            &agg,
            (
                rollout.sim_seconds,
                rollout.inference_seconds,
                t_iter.elapsed().as_secs_f64(),
            ),
            start.elapsed().as_secs_f64(),
            collector.n_diverged(),
            build,
        );
        line.randomization_scale = Some(randomization_scale);
        line.late_pushes = cfg.sim.task.pushes.late.map(|_| late_pushes);
        randomization_scale = agg.next_randomization_scale(cfg, randomization_scale);
        let path = || format!("writing {}", dir.join("metrics.jsonl").display());
        writeln!(metrics, "{}", line.to_json()).with_context(path)?;
        metrics.flush().with_context(path)?;
        bar.set_position(iteration);
        bar.set_message(progress_message(&line));
        let out_of_time = cfg.train.minutes > 0.0 && start.elapsed().as_secs_f64() > cfg.train.minutes * 60.0;
        if iteration % cfg.train.checkpoint_every == 0 || iteration == cfg.train.iterations || out_of_time {
            // The envs' state first: the model file, written last, marks the checkpoint complete.
            let ckpt = dir.join("ckpt");
            std::fs::create_dir_all(&ckpt)?;
            let envs = collector.state_bytes()?;
            learner::trainer::write_atomic(&collector_state_path(&trainer.checkpoint_stem(&ckpt)), &envs)?;
            let stem = trainer.save(
                &ckpt,
                json!({
                    "action_rngs": collector.rngs(),
                    "randomization_scale": randomization_scale,
                    "envs_crc32": policy::checkpoint::crc32(&envs),
                }),
            )?;
            prune_collector_states(&ckpt, &stem);
        }
        if out_of_time {
            break;
        }
    }
    bar.finish();
    Ok(())
}
