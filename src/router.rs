//! `dynamite router`: a zenoh router (zenoh's own router mode) that every service of a run
//! connects to.

use bus::announce_ready;

use crate::net::BusArgs;

/// Arguments of `dynamite router`.
#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Endpoints to listen on (repeatable).
    #[arg(long, default_value = "tcp/0.0.0.0:7447")]
    listen: Vec<String>,
    /// Other routers to connect to (repeatable), for multi-router deployments.
    #[arg(long)]
    connect: Vec<String>,
    /// Enable multicast scouting.
    #[arg(long)]
    multicast: bool,
}

/// Runs the router until Ctrl-C / SIGTERM.
pub fn run(args: &RouterArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let bus = BusArgs {
        run: "router".into(),
        connect: args.connect.clone(),
        listen: args.listen.clone(),
        mode: bus::Mode::Router,
        multicast: args.multicast,
        connect_timeout_s: 0.0,
    }
    .open()?;
    announce_ready("router", &args.listen.join(","));
    while !shutdown.requested() {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    bus.close()?;
    Ok(())
}
