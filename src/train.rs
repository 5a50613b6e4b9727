//! `dynamite train`: the flags of single-process training (`experiment::train`).

use crate::config::ConfigArgs;

/// Arguments of `dynamite train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run name (directory `<runs-dir>/<name>`).
    #[arg(long, default_value = "train")]
    run: String,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: std::path::PathBuf,
    /// Continue the run from its latest checkpoint: weights, normalizer, optimizer moments,
    /// learning rate, iteration, env steps, RNG streams and the envs' full state, so the next
    /// iteration is bitwise the one an uninterrupted run computes. The resolved configuration
    /// must equal the run's `config.toml`.
    #[arg(long)]
    resume: bool,
}

/// Runs `dynamite train`.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    experiment::train::run(&experiment::train::TrainRun {
        layers: args.config.layers(),
        runs_dir: args.runs_dir.clone(),
        run: args.run.clone(),
        resume: args.resume,
        build: env!("DYNAMITE_BUILD").into(),
    })
}
