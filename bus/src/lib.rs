//! dynamite's zenoh sessions: how a service joins the bus (mode, endpoints, scouting), and the
//! few operations the services use — reliable puts with blocking congestion control, FIFO
//! subscriptions, queryables that answer with the latest bytes, and `get` with a timeout.
//!
//! The payloads are opaque bytes here; `proto` gives them meaning. Zenoh's types stay inside
//! this crate so the services read as message handling, not transport plumbing.
//!
//! A session may be [`Secure`]: mutual TLS with its role's certificate from the run's
//! credentials, and, for the router, zenoh's access control ([`secure`]). A zenoh
//! configuration file can be the base of any session, so operators keep zenoh's own knobs.

pub mod secure;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, Queryable};
use zenoh::sample::Sample;

/// How a process joins the bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks only to the routers it connects to (the default: a fixed star topology that
    /// survives router restarts by reconnecting).
    Client,
    /// Also connects directly to other peers it learns about.
    Peer,
    /// Routes for others (`dynamite router`).
    Router,
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "client" => Ok(Self::Client),
            "peer" => Ok(Self::Peer),
            "router" => Ok(Self::Router),
            other => Err(format!("bus mode {other:?}: expected one of client, peer, router")),
        }
    }
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Self::Client => "client",
            Self::Peer => "peer",
            Self::Router => "router",
        }
    }
}

/// Where and how to join.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BusConfig {
    /// Session mode.
    pub mode: Mode,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Multicast scouting (off by default: a cluster's topology is given, not discovered).
    pub multicast_scouting: bool,
    /// How long to keep trying to reach the `connect` endpoints at start-up.
    pub connect_timeout: Duration,
    /// Mutual TLS with a role's credentials (and the access-control rules on a router).
    pub secure: Option<Secure>,
    /// A zenoh configuration file (json5) to start from; the fields above are set on top.
    pub zenoh_config: Option<PathBuf>,
}

/// A session's credentials and the role it joins as.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Secure {
    /// The run's credentials.
    pub credentials: secure::Credentials,
    /// Whose certificate the session presents.
    pub role: secure::Role,
}

impl Default for BusConfig {
    fn default() -> Self {
        Self {
            mode: Mode::Client,
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: Vec::new(),
            multicast_scouting: false,
            connect_timeout: Duration::from_secs(30),
            secure: None,
            zenoh_config: None,
        }
    }
}

/// A bus failure.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// The configuration was refused by zenoh.
    #[error("bus configuration {key}: {why}")]
    Config {
        /// The zenoh configuration key.
        key: &'static str,
        /// Zenoh's message.
        why: String,
    },
    /// Zenoh failed.
    #[error("bus: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> BusError {
    BusError::Zenoh(e.to_string())
}

/// Sets zenoh configuration `key` to the json5 `value`, naming the key if zenoh refuses it.
fn set(c: &mut zenoh::Config, key: &'static str, value: String) -> Result<(), BusError> {
    c.insert_json5(key, &value).map_err(|e| BusError::Config {
        key,
        why: e.to_string(),
    })
}

impl BusConfig {
    fn to_zenoh(&self) -> Result<zenoh::Config, BusError> {
        let mut c = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| BusError::Config {
                key: "zenoh_config",
                why: format!("{}: {e}", path.display()),
            })?,
            None => zenoh::Config::default(),
        };
        let list = |v: &[String]| format!("[{}]", v.iter().map(|e| format!("{e:?}")).collect::<Vec<_>>().join(","));
        set(&mut c, "mode", format!("{:?}", self.mode.as_str()))?;
        set(&mut c, "connect/endpoints", list(&self.connect))?;
        if !self.listen.is_empty() || self.mode == Mode::Client {
            set(&mut c, "listen/endpoints", list(&self.listen))?;
        }
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
        )?;
        if self.mode != Mode::Router {
            set(
                &mut c,
                "connect/timeout_ms",
                self.connect_timeout.as_millis().to_string(),
            )?;
        }
        if let Some(secure) = &self.secure {
            self.set_secure(&mut c, secure)?;
        }
        Ok(c)
    }

    /// TLS on every link with the role's certificate, client certificates required; on a
    /// router also the access-control rules.
    fn set_secure(&self, c: &mut zenoh::Config, s: &Secure) -> Result<(), BusError> {
        if let Some(ep) = self.connect.iter().chain(&self.listen).find(|e| !e.starts_with("tls/")) {
            return Err(BusError::Config {
                key: "endpoints",
                why: format!("{ep}: a secure session uses tls/ endpoints only"),
            });
        }
        let file = |p: PathBuf| format!("{:?}", p.display().to_string());
        let creds = &s.credentials;
        set(c, "transport/link/tls/root_ca_certificate", file(creds.ca()))?;
        set(c, "transport/link/tls/enable_mtls", "true".into())?;
        set(c, "transport/link/tls/connect_certificate", file(creds.cert(s.role)))?;
        set(c, "transport/link/tls/connect_private_key", file(creds.key(s.role)))?;
        if s.role == secure::Role::Router {
            set(c, "transport/link/tls/listen_certificate", file(creds.cert(s.role)))?;
            set(c, "transport/link/tls/listen_private_key", file(creds.key(s.role)))?;
            set(c, "access_control", secure::access_control().to_string())?;
        }
        Ok(())
    }
}

/// One open session.
pub struct Bus {
    session: zenoh::Session,
}

/// A received message.
#[derive(Debug, Clone)]
pub struct Message {
    /// The key it was published on.
    pub key: String,
    /// Its payload.
    pub bytes: Vec<u8>,
}

fn message(sample: &Sample) -> Message {
    Message {
        key: sample.key_expr().as_str().to_string(),
        bytes: sample.payload().to_bytes().into_owned(),
    }
}

/// A FIFO subscription.
pub struct Subscription {
    sub: Subscriber<FifoChannelHandler<Sample>>,
}

impl Subscription {
    /// The next message, waiting at most `timeout`.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<Message> {
        self.sub.recv_timeout(timeout).ok().flatten().map(|s| message(&s))
    }

    /// The next message if one is queued.
    pub fn try_recv(&self) -> Option<Message> {
        self.sub.try_recv().ok().flatten().map(|s| message(&s))
    }
}

/// A queryable; dropping it stops answering.
pub struct Served {
    _queryable: Queryable<()>,
}

impl Bus {
    /// Opens a session (waits up to `connect_timeout` for a client's router).
    pub fn open(config: &BusConfig) -> Result<Self, BusError> {
        let session = zenoh::open(config.to_zenoh()?).wait().map_err(zerr)?;
        Ok(Self { session })
    }

    /// Publishes `bytes` (reliable: TCP links and the default reliability); blocks rather than drops under congestion (large messages
    /// are otherwise lost: zenoh#1835).
    pub fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), BusError> {
        self.session
            .put(key, bytes)
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr)
    }

    /// Subscribes to `key` (wildcards allowed) with a queue of `capacity` messages.
    pub fn subscribe(&self, key: &str, capacity: usize) -> Result<Subscription, BusError> {
        let sub = self
            .session
            .declare_subscriber(key)
            .with(zenoh::handlers::FifoChannel::new(capacity))
            .wait()
            .map_err(zerr)?;
        Ok(Subscription { sub })
    }

    /// Answers queries on `key` with `answer(query key)`; `None` sends no reply.
    pub fn serve<F>(&self, key: &str, answer: F) -> Result<Served, BusError>
    where
        F: Fn(&str) -> Option<Vec<u8>> + Send + Sync + 'static,
    {
        self.serve_requests(key, move |k, _| answer(k))
    }

    /// Answers queries on `key` with `answer(query key, query payload)` (empty without one);
    /// `None` sends no reply.
    pub fn serve_requests<F>(&self, key: &str, answer: F) -> Result<Served, BusError>
    where
        F: Fn(&str, &[u8]) -> Option<Vec<u8>> + Send + Sync + 'static,
    {
        let queryable = self
            .session
            .declare_queryable(key)
            .callback(move |query| {
                let k = query.key_expr().as_str().to_string();
                let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                if let Some(bytes) = answer(&k, &payload)
                    && let Err(e) = query.reply(k.clone(), bytes).wait()
                {
                    tracing::warn!("reply on {k} failed: {e}");
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(Served { _queryable: queryable })
    }

    /// Queries `key` and returns the first successful reply within `timeout`.
    pub fn get(&self, key: &str, timeout: Duration) -> Result<Option<Vec<u8>>, BusError> {
        self.request(key, Vec::new(), timeout)
    }

    /// Queries `key` with `payload` (none if empty) and returns the first successful reply
    /// within `timeout`.
    pub fn request(&self, key: &str, payload: Vec<u8>, timeout: Duration) -> Result<Option<Vec<u8>>, BusError> {
        let mut get = self
            .session
            .get(key)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout);
        if !payload.is_empty() {
            get = get.payload(payload);
        }
        let replies = get.wait().map_err(zerr)?;
        while let Ok(reply) = replies.recv() {
            if let Ok(sample) = reply.result() {
                return Ok(Some(sample.payload().to_bytes().into_owned()));
            }
        }
        Ok(None)
    }

    /// The identities of the routers this session is connected to, sorted. A restarted router
    /// has a new identity, so a restart is visible even if the link came back between two polls.
    pub fn router_ids(&self) -> Vec<String> {
        let mut ids: Vec<String> = self
            .session
            .info()
            .routers_zid()
            .wait()
            .map(|z| z.to_string())
            .collect();
        ids.sort();
        ids
    }

    /// Peers this session is connected to.
    pub fn peers(&self) -> usize {
        self.session.info().peers_zid().wait().count()
    }

    /// Closes the session (flushes what is queued).
    pub fn close(self) -> Result<(), BusError> {
        self.session.close().wait().map_err(zerr)
    }
}

/// An unused local TCP port (for an embedded router).
pub fn free_local_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Asks `key` until a reply arrives, a stop is requested or `patience` passes.
pub fn get_until(bus: &Bus, key: &str, patience: Duration, shutdown: &Shutdown) -> Result<Option<Vec<u8>>, BusError> {
    let start = std::time::Instant::now();
    while !shutdown.requested() && start.elapsed() < patience {
        if let Some(bytes) = bus.get(key, Duration::from_secs(2))? {
            return Ok(Some(bytes));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    Ok(None)
}

/// Prints the line `ready <role> <detail>` on stdout (what `up` and the tests wait for).
pub fn announce_ready(role: &str, detail: &str) {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "ready {role} {detail}");
    let _ = out.flush();
}

/// A stop request shared by a service's loops and threads. The binary sets it from Ctrl-C /
/// SIGTERM; a caller that runs a service in-process (a test, a composing command) sets it
/// directly. Loops poll [`Shutdown::requested`] and wind down cleanly (final checkpoint, last
/// messages) instead of being killed.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// A handle nobody has asked to stop yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every holder of this handle (and its clones) to stop.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    /// Whether a stop was asked for.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_stop_requested_on_one_handle_is_seen_by_its_clones() {
        let a = super::Shutdown::new();
        let b = a.clone();
        assert!(!b.requested());
        a.request();
        assert!(b.requested());
    }

    use super::*;

    #[test]
    fn a_late_query_gets_the_latest_bytes_through_a_router() {
        let port = free_local_port().expect("port");
        let ep = format!("tcp/127.0.0.1:{port}");
        let router = Bus::open(&BusConfig {
            mode: Mode::Router,
            connect: vec![],
            listen: vec![ep.clone()],
            ..BusConfig::default()
        })
        .expect("router");
        let client = |_: ()| {
            Bus::open(&BusConfig {
                connect: vec![ep.clone()],
                ..BusConfig::default()
            })
            .expect("client")
        };
        let (a, b) = (client(()), client(()));
        let latest = std::sync::Arc::new(std::sync::Mutex::new(vec![1u8, 2, 3]));
        let l2 = latest.clone();
        let _served = a
            .serve("t/latest", move |_| {
                Some(l2.lock().map(|v| v.clone()).unwrap_or_default())
            })
            .expect("serve");
        let sub = b.subscribe("t/data/*", 16).expect("sub");
        // The subscription needs a moment to propagate; retry the put until it arrives.
        let big = vec![7u8; 3 << 20];
        let mut got = None;
        for _ in 0..50 {
            a.put("t/data/x", big.clone()).expect("put");
            got = sub.recv_timeout(Duration::from_millis(100));
            if got.is_some() {
                break;
            }
        }
        let got = got.expect("a 3 MiB message arrives");
        assert_eq!(got.key, "t/data/x");
        assert_eq!(got.bytes.len(), 3 << 20);
        let reply = b.get("t/latest", Duration::from_secs(5)).expect("get");
        assert_eq!(reply, Some(vec![1, 2, 3]));
        assert_eq!(b.router_ids().len(), 1);
        drop(router);
    }
}
