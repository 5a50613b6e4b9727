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
    #[arg(long, conflicts_with = "resume_if_any")]
    resume: bool,
    /// Continue the run from its newest complete checkpoint when it has one, else start it: the
    /// one command an orchestrator (Docker Swarm, compose) runs for the first start and for every
    /// restart of the learner.
    #[arg(long)]
    resume_if_any: bool,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
}

/// Runs the learner until its budget is spent or it is stopped.
pub fn run(args: &LearnerArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let cfg = args.config.resolve_run()?;
    let dir = spec::run_dir(&args.runs_dir, &args.bus.run)?;
    let resume = args.resume || (args.resume_if_any && learner::latest_checkpoint(&dir.join("ckpt"))?.is_some());
    if args.resume_if_any {
        tracing::info!(
            "{}: {}",
            dir.display(),
            if resume {
                "resuming from its newest checkpoint"
            } else {
                "no checkpoint yet: starting"
            }
        );
    }
    let at = learner::service::LearnerRun {
        run: args.bus.run.clone(),
        dir,
        resume,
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
