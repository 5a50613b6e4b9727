//! `dynamite actor`: the flags of the actor service (`actor::service`) and its start.

use std::time::Duration;

use crate::net::BusArgs;

/// Arguments of `dynamite actor`.
#[derive(Debug, clap::Args)]
pub struct ActorArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// This actor's index: its id is `a<index>` and its env columns start at
    /// `index * envs` (env seeds derive from the column), so indices must be distinct.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// Envs to simulate (default: the run's `dist.actor_envs`).
    #[arg(long)]
    envs: Option<usize>,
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
        envs: args.envs,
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
