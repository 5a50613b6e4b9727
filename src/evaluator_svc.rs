//! `dynamite evaluator`: the flags of the evaluator service (`evaluator::service`) and its start.

use std::path::PathBuf;
use std::time::Duration;

use crate::net::BusArgs;

/// Arguments of `dynamite evaluator`.
#[derive(Debug, clap::Args)]
pub struct EvaluatorArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Directory holding run directories (results go to `<runs-dir>/<run>/eval/`).
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Episodes per checkpoint (default: the run's `dist.eval_episodes`).
    #[arg(long)]
    episodes: Option<usize>,
    /// Evaluation seed.
    #[arg(long, default_value_t = 12345)]
    seed: u64,
    /// A suite to run beyond the in-distribution evaluation (`id`: none): `sweeps`, `push`,
    /// `all` or `representation`, on the final checkpoint and every `--suite-every` versions;
    /// results in `<runs-dir>/<run>/eval/v<version>.suite/`.
    #[arg(long, default_value = "id", value_parser = ["id", "sweeps", "push", "all", "representation"])]
    suite: String,
    /// Run `--suite` on every version divisible by this (0: the final checkpoint only).
    #[arg(long, default_value_t = 0)]
    suite_every: u64,
    /// Episodes per sweep level / push magnitude of `--suite`.
    #[arg(long, default_value_t = 10)]
    suite_episodes: usize,
    /// Seconds to wait for the learner's configuration, and for a sign of life from it (its
    /// metrics or a checkpoint) before stopping.
    #[arg(long, default_value_t = 300.0)]
    wait_s: f64,
}

/// Runs the evaluator until the learner finishes the run (and its final checkpoint is
/// evaluated) or it is stopped.
pub fn run(args: &EvaluatorArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let at = evaluator::service::EvaluatorRun {
        run: args.bus.run.clone(),
        out_dir: spec::run_dir(&args.runs_dir, &args.bus.run)?.join("eval"),
        episodes: args.episodes,
        seed: args.seed,
        suite: args.suite.clone(),
        suite_every: args.suite_every,
        suite_episodes: args.suite_episodes,
        wait: Duration::from_secs_f64(args.wait_s),
    };
    evaluator::service::run(
        args.bus.open(bus::secure::Role::Evaluator)?,
        args.bus.keys()?,
        &at,
        shutdown,
    )
}
