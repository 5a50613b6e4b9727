//! What every service's command shares: the bus flags (`--connect`, `--listen`, `--mode`,
//! `--run`) and the run's keys, and the Ctrl-C / SIGTERM handler behind the services'
//! `Shutdown`.

use std::time::Duration;

use anyhow::Context;
use bus::{Bus, BusConfig, Mode, Shutdown};
use proto::keys::Keys;

/// Bus flags shared by every service.
#[derive(Debug, Clone, clap::Args)]
pub struct BusArgs {
    /// Run id (the key prefix `dynamite/<run>/`, and `runs/<run>` on disk).
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Endpoints to connect to (repeatable), e.g. `tcp/10.0.0.5:7447`.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// Endpoints to listen on (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Session mode: client (through the router), peer or router.
    #[arg(long, default_value = "client")]
    pub mode: Mode,
    /// Enable multicast scouting (off: the topology is given by `--connect`).
    #[arg(long)]
    pub multicast: bool,
    /// Seconds to keep trying to reach `--connect` at start-up.
    #[arg(long, default_value_t = 30.0)]
    pub connect_timeout_s: f64,
}

impl BusArgs {
    /// Opens the session.
    pub fn open(&self) -> anyhow::Result<Bus> {
        let cfg = BusConfig {
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            multicast_scouting: self.multicast,
            connect_timeout: Duration::from_secs_f64(self.connect_timeout_s.max(0.0)),
        };
        Bus::open(&cfg).with_context(|| format!("joining the bus at {:?}", self.connect))
    }

    /// The run's keys.
    pub fn keys(&self) -> anyhow::Result<Keys> {
        Keys::new(&self.run).map_err(anyhow::Error::msg)
    }
}

/// Installs the Ctrl-C / SIGTERM handler that asks the services holding `shutdown` to stop.
pub fn install_stop_handler(shutdown: &Shutdown) {
    let shutdown = shutdown.clone();
    if let Err(e) = ctrlc::set_handler(move || shutdown.request()) {
        tracing::warn!("cannot install the Ctrl-C handler: {e}");
    }
}
