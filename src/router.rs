//! `dynamite router`: a zenoh router (zenoh's own router mode) that every service of a run
//! connects to. With `--secure` it accepts only TLS links whose client certificate the run's
//! authority signed, and enforces the roles' access-control rules (`bus::secure`).

use std::path::PathBuf;

use bus::announce_ready;
use bus::secure::Role;

use crate::net::BusArgs;

/// Arguments of `dynamite router`.
#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Endpoints to listen on (repeatable). Loopback unless told otherwise: give the address
    /// of an interface other machines reach (`tls/0.0.0.0:7447` for every interface).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    listen: Vec<String>,
    /// Other routers to connect to (repeatable), for multi-router deployments.
    #[arg(long)]
    connect: Vec<String>,
    /// Enable multicast scouting.
    #[arg(long)]
    multicast: bool,
    /// The run's credentials directory (`dynamite credentials`): TLS with client certificates
    /// and the run's access-control rules.
    #[arg(long)]
    secure: Option<PathBuf>,
    /// A zenoh configuration file (json5) to start from; the flags above are set on top of it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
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
        secure: args.secure.clone(),
        zenoh_config: args.zenoh_config.clone(),
    }
    .open(Role::Router)?;
    announce_ready("router", &args.listen.join(","));
    while !shutdown.requested() {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    bus.close()?;
    Ok(())
}
