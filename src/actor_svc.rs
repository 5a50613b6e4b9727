//! `dynamite actor`: the flags of the actor service (`actor::service`) and its start.

use std::time::Duration;

use crate::net::BusArgs;

/// Arguments of `dynamite actor`.
#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// The slot of env columns to ask the learner for: id `a<index>`, columns from
    /// `index * dist.actor_envs` (env seeds derive from the column). Without it, or when it is
    /// held by a live actor, the learner gives the lowest free slot; with none free the actor is
    /// a spare that takes over the first slot whose holder falls silent.
    #[arg(long)]
    index: Option<usize>,
    /// Simulation threads (default: the run's `train.sim_threads`).
    #[arg(long)]
    sim_threads: Option<usize>,
    /// Seconds to wait for the learner's configuration and weights, and for word from it
    /// (weights, or an answer to the latest-weights query) before stopping.
    #[arg(long, default_value_t = 300.0)]
    wait_s: f64,
}

/// Runs the actor until the learner finishes the run or it is stopped.
pub fn run(args: &ActorArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let at = actor::service::ActorRun {
        run: args.bus.run.clone(),
        index: args.index,
        sim_threads: args.sim_threads,
        wait: Duration::from_secs_f64(args.wait_s),
    };
    actor::service::run(
        args.bus.open(bus::secure::Role::Actor)?,
        args.bus.keys()?,
        &at,
        shutdown,
    )
}
