//! `dynamite watch`: a compact, refreshing terminal view of a live run from its metrics and
//! heartbeats on the bus (iteration, env steps/s, returns, episode length, losses, actors and
//! their speed and lag, drops, the evaluator's latest result). `dynamite up` shows the same
//! view.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use prost::Message as _;
use proto::{Heartbeat, Metrics};

use crate::net::BusArgs;

/// Arguments of `dynamite watch`.
#[derive(Debug, clap::Args)]
pub struct WatchArgs {
    #[command(flatten)]
    bus: BusArgs,
    /// Print one line per iteration instead of redrawing the screen.
    #[arg(long)]
    plain: bool,
}

/// What the view knows.
#[derive(Debug, Default)]
pub struct LiveView {
    learner: BTreeMap<String, f64>,
    evaluator: BTreeMap<String, f64>,
    actors: BTreeMap<String, (Heartbeat, Instant)>,
    /// Messages that could not be decoded.
    pub undecodable: u64,
    /// The learner reported this many iterations.
    pub iteration: u64,
    /// Services restarted by `dynamite up`, by name (empty elsewhere).
    pub restarts: BTreeMap<String, u32>,
}

impl LiveView {
    /// Takes in one message from `metrics/*` or `heartbeat/*` (any run id; the subscription
    /// decides the run).
    pub fn ingest(&mut self, msg: &bus::Message) {
        if msg.key.contains("/heartbeat/") {
            match Heartbeat::decode(msg.bytes.as_slice()) {
                Ok(hb) => {
                    self.actors.insert(hb.actor_id.clone(), (hb, Instant::now()));
                }
                Err(_) => self.undecodable += 1,
            }
            return;
        }
        match Metrics::decode(msg.bytes.as_slice()) {
            Ok(m) if m.source == "learner" => {
                self.iteration = m.iteration;
                self.learner = m.scalars.into_iter().collect();
            }
            Ok(m) if m.source == "evaluator" => {
                if m.iteration > 0 {
                    self.evaluator = m.scalars.into_iter().collect();
                    self.evaluator.insert("version".into(), m.iteration as f64);
                }
            }
            Ok(_) => {}
            Err(_) => self.undecodable += 1,
        }
    }

    fn get(&self, key: &str) -> String {
        self.learner
            .get(key)
            .map(|v| format_value(*v))
            .unwrap_or_else(|| "-".into())
    }

    /// The view as text.
    pub fn render(&self, run: &str) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "run {run} | iteration {} | env steps {} | {} env steps/s (sim {} s, inference {} s, update {} s, waiting {} s)",
            self.iteration,
            self.get("env_steps"),
            self.get("env_steps_per_s"),
            self.get("time_sim_s"),
            self.get("time_inference_s"),
            self.get("time_update_s"),
            self.get("time_waiting_s"),
        );
        let _ = writeln!(
            s,
            "episodes: return {} | length {} | time-outs {} | tracking {} m/s",
            self.get("episode/return"),
            self.get("episode/length"),
            self.get("episode/timeout_fraction"),
            self.get("episode/tracking_error_xy"),
        );
        let _ = writeln!(
            s,
            "losses: surrogate {} | value {} | entropy {} | kl {} | lr {} | action std {}",
            self.get("loss/surrogate"),
            self.get("loss/value"),
            self.get("loss/entropy"),
            self.get("loss/kl"),
            self.get("loss/learning_rate"),
            self.get("action_std"),
        );
        let live = self
            .actors
            .values()
            .filter(|(_, t)| t.elapsed() < Duration::from_secs(5))
            .count();
        let _ = writeln!(
            s,
            "actors: {live} live of {} seen | spares waiting for columns {} | slot take-overs {}",
            self.actors.len(),
            self.get("bus/spares"),
            self.get("bus/slot_takeovers"),
        );
        for (id, (hb, t)) in &self.actors {
            let _ = writeln!(
                s,
                "  {id:>6}: {:>4} envs | {:>7.0} env steps/s | version {} lag {} | chunks {} | last heard {:.1} s ago",
                hb.n_envs,
                hb.env_steps_per_s,
                hb.policy_version,
                hb.lag,
                hb.chunks_sent,
                t.elapsed().as_secs_f64()
            );
        }
        let counters: Vec<String> = self
            .learner
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("bus/counters/").map(|c| format!("{c} {v}")))
            .collect();
        let _ = writeln!(
            s,
            "bus: {}",
            if counters.is_empty() {
                "no drops".into()
            } else {
                counters.join(" | ")
            }
        );
        if !self.restarts.is_empty() {
            let _ = writeln!(s, "restarts: {}", self.restarts_text());
        }
        if !self.evaluator.is_empty() {
            let e = |k: &str| {
                self.evaluator
                    .get(k)
                    .map(|v| format_value(*v))
                    .unwrap_or_else(|| "-".into())
            };
            let _ = writeln!(
                s,
                "evaluator: v{} | {} episodes | time-outs {} | tracking {} m/s | return {}",
                e("version"),
                e("episodes"),
                e("timeout_fraction"),
                e("tracking_error_xy"),
                e("mean_return"),
            );
        }
        s
    }

    /// One line per iteration (for logs and non-terminals).
    pub fn line(&self) -> String {
        let mut line = format!(
            "it {} | steps {} | {} steps/s | ret {} | len {} | kl {} | actors {}",
            self.iteration,
            self.get("env_steps"),
            self.get("env_steps_per_s"),
            self.get("episode/return"),
            self.get("episode/length"),
            self.get("loss/kl"),
            self.get("bus/actors_live"),
        );
        if !self.restarts.is_empty() {
            line.push_str(&format!(" | restarts {}", self.restarts_text()));
        }
        line
    }

    fn restarts_text(&self) -> String {
        let parts: Vec<String> = self.restarts.iter().map(|(name, n)| format!("{name} {n}")).collect();
        parts.join(", ")
    }
}

fn format_value(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else if v.abs() >= 1000.0 || v == v.trunc() {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else if v.abs() < 1e-3 {
        format!("{v:.2e}")
    } else {
        format!("{v:.4}")
    }
}

/// Runs the view until Ctrl-C.
pub fn run(args: &WatchArgs, shutdown: &bus::Shutdown) -> anyhow::Result<()> {
    let keys = args.bus.keys()?;
    let bus = args.bus.open(bus::secure::Role::Watch)?;
    let metrics = bus.subscribe(&keys.metrics_all(), 1024)?;
    let heartbeats = bus.subscribe(&keys.heartbeat_all(), 1024)?;
    let mut view = LiveView::default();
    let mut last_draw = Instant::now();
    let mut last_iteration = u64::MAX;
    while !shutdown.requested() {
        while let Some(m) = heartbeats.try_recv() {
            view.ingest(&m);
        }
        if let Some(m) = metrics.recv_timeout(Duration::from_millis(100)) {
            view.ingest(&m);
        }
        if args.plain {
            if view.iteration != last_iteration && !view.learner.is_empty() {
                println!("{}", view.line());
                last_iteration = view.iteration;
            }
        } else if last_draw.elapsed() > Duration::from_secs(1) {
            print!("\x1b[H\x1b[2J{}", view.render(&args.bus.run));
            use std::io::Write;
            let _ = std::io::stdout().flush();
            last_draw = Instant::now();
        }
    }
    Ok(())
}
