//! `dynamite train`: single-process PPO (env batch + policy + update, no bus), with a progress
//! bar, per-iteration JSONL metrics and periodic checkpoints. The same [`Collector`] and
//! [`Trainer`] run in the actor and learner services.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actor::Collector;
use anyhow::Context;
use learner::{Trainer, TrainerSetup, latest_checkpoint};
use serde_json::json;
use sim::EpisodeSummary;

use crate::config::{ConfigArgs, RunConfig};

/// Arguments of `dynamite train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run name (directory `runs/<name>`).
    #[arg(long, default_value = "train")]
    run: String,
    /// Continue the run from its latest checkpoint: weights, normalizer, optimizer moments,
    /// learning rate, iteration, env steps, RNG streams and the envs' full state, so the next
    /// iteration is bitwise the one an uninterrupted run computes. The resolved configuration
    /// must equal the run's `config.toml`.
    #[arg(long)]
    resume: bool,
}

impl TrainArgs {
    /// Arguments for training run `run` with `config` (resuming it from its newest checkpoint if
    /// `resume`).
    pub fn new(config: ConfigArgs, run: String, resume: bool) -> Self {
        Self { config, run, resume }
    }
}

/// The simulation identity stored in checkpoints.
pub fn sim_identity(args: &ConfigArgs) -> String {
    format!("{}/{}/{}", args.task, args.gains, args.rewards)
}

/// Episode statistics of one iteration.
#[derive(Debug, Default)]
pub struct EpisodeAgg {
    n: usize,
    ret: f64,
    len: f64,
    timeouts: usize,
    diverged: usize,
    track_xy: f64,
    track_n: usize,
    terms: std::collections::BTreeMap<String, f64>,
}

impl EpisodeAgg {
    /// Adds one episode.
    pub fn add(&mut self, ep: &EpisodeSummary) {
        self.add_parts(
            ep.total_reward,
            ep.length,
            ep.reason.is_termination(),
            ep.reason == sim::EndReason::Diverged,
            ep.tracking_error_xy,
            ep.terms.iter().map(|(k, v)| (k.as_str(), *v)),
        );
    }

    /// Adds one episode from its parts (as carried in trajectory chunks).
    pub fn add_parts<'a>(
        &mut self,
        total_reward: f32,
        length: u32,
        terminated: bool,
        diverged: bool,
        tracking_error_xy: f32,
        terms: impl Iterator<Item = (&'a str, f32)>,
    ) {
        self.n += 1;
        self.ret += total_reward as f64;
        self.len += length as f64;
        self.timeouts += usize::from(!terminated);
        self.diverged += usize::from(diverged);
        if tracking_error_xy.is_finite() {
            self.track_xy += tracking_error_xy as f64;
            self.track_n += 1;
        }
        for (name, v) in terms {
            *self.terms.entry(name.to_string()).or_default() += v as f64;
        }
    }

    /// Mean length in control steps of the episodes added (None when none ended).
    pub fn mean_length(&self) -> Option<f32> {
        (self.n > 0).then(|| (self.len / self.n as f64) as f32)
    }

    /// Mean tracking error of the episodes long enough to measure it (None when there are none).
    pub fn mean_tracking_error(&self) -> Option<f32> {
        (self.track_n > 0).then(|| (self.track_xy / self.track_n as f64) as f32)
    }

    /// Means over the episodes added (nulls when none ended).
    pub fn to_json(&self) -> serde_json::Value {
        let n = self.n.max(1) as f64;
        let terms: serde_json::Map<String, serde_json::Value> =
            self.terms.iter().map(|(k, v)| (k.clone(), json!(v / n))).collect();
        json!({
            "episodes": self.n,
            "return": if self.n > 0 { json!(self.ret / n) } else { json!(null) },
            "length": if self.n > 0 { json!(self.len / n) } else { json!(null) },
            "timeout_fraction": if self.n > 0 { json!(self.timeouts as f64 / n) } else { json!(null) },
            "diverged": self.diverged,
            "tracking_error_xy": if self.track_n > 0 { json!(self.track_xy / self.track_n as f64) } else { json!(null) },
            "terms": terms,
        })
    }
}

/// The trainer's setup for a run.
pub fn trainer_setup(cfg: &RunConfig, sim_id: &str) -> TrainerSetup {
    TrainerSetup {
        model: cfg.model.clone(),
        ppo: cfg.ppo.clone(),
        seed: cfg.train.seed,
        sim_preset: sim_id.to_string(),
        obs_layout: actor::obs_layout(),
    }
}

/// Checks that a resumed run's resolved configuration equals the one it was started with
/// (budgets aside: a resumed run may be given more iterations or minutes).
pub fn check_resume_config(cfg: &RunConfig, dir: &Path) -> anyhow::Result<()> {
    let saved = std::fs::read_to_string(dir.join("config.toml")).context("reading the run's config.toml")?;
    let mut budget_free = cfg.clone();
    let saved_cfg: toml::Table = saved.parse().context("parsing the run's config.toml")?;
    if let Some(train) = saved_cfg.get("train").and_then(|t| t.as_table()) {
        budget_free.train.iterations = train.get("iterations").and_then(|v| v.as_integer()).unwrap_or(0) as u64;
        budget_free.train.minutes = train.get("minutes").and_then(|v| v.as_float()).unwrap_or(0.0);
    }
    if saved != budget_free.to_toml()? {
        anyhow::bail!(
            "the resolved configuration differs from {}/config.toml; pass the run's flags",
            dir.display()
        );
    }
    Ok(())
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
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = args.config.resolve_run()?;
    let dir = PathBuf::from("runs").join(&args.run);
    let sim_id = sim_identity(&args.config);
    let setup = trainer_setup(&cfg, &sim_id);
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
        check_resume_config(&cfg, &dir)?;
        let stem = latest_checkpoint(&dir.join("ckpt"))?
            .with_context(|| format!("no complete checkpoint in {}", dir.join("ckpt").display()))?;
        let (trainer, extra) = Trainer::resume(setup, &stem)?;
        if let Some(scale) = extra.get("randomization_scale").and_then(serde_json::Value::as_f64) {
            randomization_scale = scale as f32;
        }
        let envs = collector_state_path(&stem);
        if envs.exists() {
            let bytes = std::fs::read(&envs).with_context(|| format!("reading {}", envs.display()))?;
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
        std::fs::create_dir_all(dir.join("ckpt")).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.toml"), cfg.to_toml()?).context("writing config.toml")?;
        Trainer::new(setup)?
    };
    train(&cfg, &dir, trainer, collector, randomization_scale)
}

/// The metrics line of one iteration.
pub fn metrics_line(
    trainer: &Trainer,
    report: &learner::UpdateReport,
    episodes: &EpisodeAgg,
    timing: (f64, f64, f64),
    wall_s: f64,
    diverged_total: u64,
) -> serde_json::Value {
    let (t_sim, t_inf, t_iter) = timing;
    json!({
        "iteration": trainer.iteration(), "env_steps": trainer.env_steps(), "wall_s": wall_s,
        "build": env!("DYNAMITE_BUILD"),
        "env_steps_per_s": report.env_steps as f64 / t_iter.max(1e-9), "batch_env_steps": report.env_steps,
        "time_sim_s": t_sim, "time_inference_s": t_inf, "time_update_s": report.seconds,
        "episode": episodes.to_json(), "loss": report.stats, "aux_targets": sim::dynamics::TARGET_NAMES,
        "gradient_flow": report.gradient_flow, "action_std": report.action_std,
        "diverged_total": diverged_total,
    })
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
pub fn progress_message(line: &serde_json::Value) -> String {
    let f = |v: &serde_json::Value, p: usize| v.as_f64().map(|x| format!("{x:.p$}")).unwrap_or_else(|| "-".into());
    format!(
        "ret {} len {} | {} steps/s | kl {} lr {}",
        f(&line["episode"]["return"], 2),
        f(&line["episode"]["length"], 0),
        f(&line["env_steps_per_s"], 0),
        f(&line["loss"]["kl"], 4),
        line["loss"]["learning_rate"]
            .as_f64()
            .map(|x| format!("{x:.1e}"))
            .unwrap_or_else(|| "-".into()),
    )
}

/// Before a resume from the checkpoint of iteration `first_iteration - 1`: the metrics lines of
/// that iteration and later belong to a run that went past the checkpoint and was stopped, and
/// the resumed run recomputes them. They move from `metrics.jsonl` (rewritten atomically) to the
/// end of `metrics.superseded.jsonl`, so the curve has each iteration once and nothing is lost.
fn set_aside_metrics_after(path: &Path, first_iteration: u64) -> anyhow::Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let (keep, superseded): (Vec<&str>, Vec<&str>) = text.lines().filter(|l| !l.trim().is_empty()).partition(|l| {
        serde_json::from_str::<serde_json::Value>(l)
            .ok()
            .and_then(|v| v["iteration"].as_u64())
            .is_none_or(|it| it < first_iteration)
    });
    if superseded.is_empty() {
        return Ok(());
    }
    let mut aside = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path.with_file_name("metrics.superseded.jsonl"))?;
    for line in &superseded {
        writeln!(aside, "{line}")?;
    }
    aside.sync_all()?;
    let kept: String = keep.iter().map(|l| format!("{l}\n")).collect();
    learner::trainer::write_atomic(path, kept.as_bytes())?;
    Ok(())
}

/// Runs iterations until the budget is spent. `randomization_scale` is the randomization
/// curriculum's scale for the first of them (saved with every checkpoint).
fn train(
    cfg: &RunConfig,
    dir: &Path,
    mut trainer: Trainer,
    mut collector: Collector,
    mut randomization_scale: f32,
) -> anyhow::Result<()> {
    let curriculum = &cfg.sim.task.randomization_curriculum;
    let first_iteration = trainer.iteration() + 1;
    // A resumed run appends to the metrics of the iterations before it.
    if first_iteration > 1 {
        set_aside_metrics_after(&dir.join("metrics.jsonl"), first_iteration)?;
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
        let rollout = collector.collect(trainer.model(), &frozen)?;
        let mut agg = EpisodeAgg::default();
        for (_, ep) in &rollout.episodes {
            agg.add(ep);
        }
        let report = trainer.update(&rollout.storage, &rollout.last_values)?;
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
        );
        line["randomization_scale"] = json!(randomization_scale);
        randomization_scale = curriculum.next_scale(
            randomization_scale,
            agg.mean_length().map(|l| l / cfg.sim.episode_steps() as f32),
            agg.mean_tracking_error(),
        );
        writeln!(metrics, "{line}")?;
        metrics.flush()?;
        bar.set_position(iteration);
        bar.set_message(progress_message(&line));
        let out_of_time = cfg.train.minutes > 0.0 && start.elapsed().as_secs_f64() > cfg.train.minutes * 60.0;
        if iteration % cfg.train.checkpoint_every == 0 || iteration == cfg.train.iterations || out_of_time {
            // The envs' state first: the model file, written last, marks the checkpoint complete.
            let ckpt = dir.join("ckpt");
            std::fs::create_dir_all(&ckpt)?;
            learner::trainer::write_atomic(
                &collector_state_path(&trainer.checkpoint_stem(&ckpt)),
                &collector.state_bytes()?,
            )?;
            let stem = trainer.save(
                &ckpt,
                json!({ "action_rngs": collector.rngs(), "randomization_scale": randomization_scale }),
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
