//! What every service shares: the bus flags (`--connect`, `--listen`, `--mode`, `--run`),
//! the run's keys and the receiver's expectations, the stop flag set by Ctrl-C / SIGTERM, and
//! the readiness line tests and `up` wait for.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::{Bus, BusConfig, Mode};
use proto::keys::Keys;
use proto::validate::{Expect, Limits};

use crate::config::RunConfig;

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

/// What a service of this run accepts.
pub fn expect(run: &str, cfg: &RunConfig) -> anyhow::Result<Expect> {
    Ok(Expect {
        run_id: run.to_string(),
        config_hash: cfg.config_hash()?,
        limits: limits(cfg),
    })
}

/// The run's message size limit.
pub fn limits(cfg: &RunConfig) -> Limits {
    Limits {
        max_message_bytes: (cfg.dist.max_message_mib * 1024.0 * 1024.0) as usize,
    }
}

static STOP: AtomicBool = AtomicBool::new(false);

/// Installs the Ctrl-C / SIGTERM handler that asks the service to stop cleanly.
pub fn install_stop_handler() {
    if let Err(e) = ctrlc::set_handler(|| STOP.store(true, Ordering::SeqCst)) {
        tracing::warn!("cannot install the Ctrl-C handler: {e}");
    }
}

/// Whether a stop was asked for.
pub fn stopping() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Prints the line `ready <role> <detail>` on stdout (what `up` and the tests wait for).
pub fn announce_ready(role: &str, detail: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "ready {role} {detail}");
    let _ = out.flush();
}

/// Asks `key` until a reply arrives, the stop flag is set or `patience` passes.
pub fn get_until(bus: &Bus, key: &str, patience: Duration) -> anyhow::Result<Option<Vec<u8>>> {
    let start = Instant::now();
    while !stopping() && start.elapsed() < patience {
        if let Some(bytes) = bus.get(key, Duration::from_secs(2))? {
            return Ok(Some(bytes));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(None)
}

/// Monotonic counters with names, reported in metrics.
#[derive(Debug, Default, Clone)]
pub struct Counters(pub std::collections::BTreeMap<String, u64>);

impl Counters {
    /// Adds `n` to `name`.
    pub fn add(&mut self, name: &str, n: u64) {
        *self.0.entry(name.to_string()).or_default() += n;
    }
}
