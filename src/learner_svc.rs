//! `dynamite learner`: the flags of the learner service (`learner::service`) and its start.

use std::path::PathBuf;

use crate::config::ConfigArgs;
use crate::net::BusArgs;

/// Arguments of `dynamite learner`.
#[derive(Debug, clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    config: ConfigArgs,
    /// Continue the run from its newest complete checkpoint (weights, normalizer, optimizer
    /// moments, learning rate, iteration, env steps, shuffling stream).
    #[arg(long)]
    resume: bool,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
}

/// Runs the learner until its budget is spent or it is stopped.
pub fn run(args: &LearnerArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let cfg = args.config.resolve_run()?;
    let at = learner::service::LearnerRun {
        run: args.bus.run.clone(),
        dir: spec::run_dir(&args.runs_dir, &args.bus.run)?,
        resume: args.resume,
        sim_identity: args.config.layers().sim_identity(),
        watch_router: args.bus.mode == bus::Mode::Client,
        build: env!("DYNAMITE_BUILD").to_string(),
    };
    learner::service::run(
        args.bus.open(bus::secure::Role::Learner)?,
        args.bus.keys()?,
        cfg,
        at,
        shutdown,
    )
}
