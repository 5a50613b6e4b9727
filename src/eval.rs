//! `dynamite eval --ckpt …`: the walking criterion and, with `--suite`, the evaluation suite
//! (`evaluator::walking`, `evaluator::suite`).

use std::path::PathBuf;

use actor::CheckpointDriver;
use evaluator::walking::{evaluate, evaluate_under_randomization};

use crate::config::ConfigArgs;

/// Arguments of `dynamite eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Model file stem or path (`runs/R/ckpt/v000100`, with or without extension).
    #[arg(long)]
    ckpt: PathBuf,
    /// Full episodes to run.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Parallel envs.
    #[arg(long, default_value_t = 50)]
    envs: usize,
    /// Evaluation seed.
    #[arg(long, default_value_t = 12345)]
    seed: u64,
    /// Simulation threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// `id`: the in-distribution evaluation (walking criterion); `sweeps`: the OOD sweeps;
    /// `push`: push recovery; `all`: sweeps and push recovery (episodes are per level);
    /// `representation`: probes, mutual information, disentanglement and geometry of the
    /// policy's latent on the task with its domain randomization.
    #[arg(long, default_value = "id", value_parser = ["id", "sweeps", "push", "all", "representation"])]
    suite: String,
    /// Where `--suite` writes suite.json, suite.md and the plots (default: next to the checkpoint,
    /// `<stem>.eval/`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Runs the evaluation and prints its summary.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    if args.episodes == 0 || args.envs == 0 {
        anyhow::bail!(
            "`--episodes` = {} and `--envs` = {}: allowed >= 1 each (no episodes give no statistics)",
            args.episodes,
            args.envs
        );
    }
    let stem = args.ckpt.with_extension("");
    // The presets not given as flags are the checkpoint's own.
    let layers = args.config.for_checkpoint(&stem)?;
    let mut driver = CheckpointDriver::load(&stem, &layers.sim_identity(), 1)?;
    if args.suite != "id" {
        let out = args.out.clone().unwrap_or_else(|| stem.with_extension("eval"));
        let report = evaluator::suite::run_suite(
            &mut driver,
            layers.resolve()?,
            &args.suite,
            args.episodes,
            args.seed,
            args.threads,
            &stem.display().to_string(),
            &out,
        )?;
        println!("{}", evaluator::suite::markdown(&report));
        println!(
            "wrote {} ({:.0} s{})",
            out.display(),
            report.wall_s,
            report
                .seconds_per_1000_episodes
                .map(|x| format!(", {x:.0} s per 1000 episodes"))
                .unwrap_or_default()
        );
        return Ok(());
    }
    let mut summary = evaluate(
        &mut driver,
        layers.resolve()?,
        args.episodes,
        args.envs,
        args.seed,
        args.threads,
    )?;
    summary.under_randomization = Some(evaluate_under_randomization(
        &mut driver,
        layers.resolve()?,
        args.episodes,
        args.envs,
        args.seed,
        args.threads,
    )?);
    summary.checkpoint = Some(stem.display().to_string());
    println!("{}", String::from_utf8_lossy(&spec::json::pretty(&summary)));
    Ok(())
}
