//! What every service's command shares: the bus flags (`--connect`, `--listen`, `--mode`,
//! `--run`, `--secure`, `--zenoh-config`) and the run's keys, and the Ctrl-C / SIGTERM handler
//! behind the services' `Shutdown`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use bus::secure::{Credentials, Role};
use bus::{Bus, BusConfig, Mode, Secure, Shutdown};
use proto::keys::Keys;

/// Bus flags shared by every service.
#[derive(Debug, Clone, clap::Args)]
pub struct BusArgs {
    /// Run id (the key prefix `dynamite/<run>/`, and `runs/<run>` on disk).
    #[arg(long, default_value = "default")]
    pub run: String,
    /// Endpoints to connect to (repeatable), e.g. `tls/10.0.0.5:7447`.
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
    /// The run's credentials directory (`dynamite credentials`): mutual TLS with this
    /// service's certificate; endpoints must be `tls/`.
    #[arg(long)]
    pub secure: Option<PathBuf>,
    /// A zenoh configuration file (json5) the session starts from; the flags above are set
    /// on top of it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl BusArgs {
    /// Flags for a client of the router at `endpoint`, with the credentials in `secure`.
    pub fn client(run: &str, endpoint: &str, secure: Option<PathBuf>) -> Self {
        Self {
            run: run.to_string(),
            connect: vec![endpoint.to_string()],
            listen: Vec::new(),
            mode: Mode::Client,
            multicast: false,
            connect_timeout_s: 10.0,
            secure,
            zenoh_config: None,
        }
    }

    /// Opens the session as `role` (whose certificate it presents when `--secure` is given).
    pub fn open(&self, role: Role) -> anyhow::Result<Bus> {
        let secure = match &self.secure {
            Some(dir) => Some(Secure {
                credentials: Credentials::open(dir, role).context("--secure")?,
                role,
            }),
            None => None,
        };
        let cfg = BusConfig {
            mode: self.mode,
            connect: self.connect.clone(),
            listen: self.listen.clone(),
            multicast_scouting: self.multicast,
            connect_timeout: Duration::from_secs_f64(self.connect_timeout_s.max(0.0)),
            secure,
            zenoh_config: self.zenoh_config.clone(),
        };
        Bus::open(&cfg).with_context(|| format!("joining the bus at {:?} as the {}", self.connect, role.name()))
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
