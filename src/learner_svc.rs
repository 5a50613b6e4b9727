//! `dynamite learner`: collects trajectory chunks from the bus until the batch target is met,
//! runs the PPO + aux update, broadcasts weights (and answers `weights/latest`), serves the
//! run's configuration, writes and announces checkpoints, and publishes metrics.
//!
//! Synchronous mode (`dist.max_policy_lag = 0`, the default) waits for `ppo.n_envs` env columns
//! produced by the current weights; an actor that misses `dist.missed_heartbeats` heartbeats is
//! dropped from the iteration, and after `dist.iteration_timeout_s` the iteration proceeds with
//! what arrived. Every rejected, stale, surplus or lost chunk is counted.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use learner::{Trainer, latest_checkpoint};
use prost::Message;
use proto::validate::{ChunkShape, Expect, decode_chunk, decode_for_run};
use proto::{
    CheckpointAnnounce, CheckpointBytes, Header, Heartbeat, Metrics, RunControl, RunSpec, TrajectoryChunk, Weights,
};
use serde_json::json;

use crate::config::{ConfigArgs, RunConfig};
use crate::net::{BusArgs, Counters, announce_ready, expect, stopping};
use crate::train::{EpisodeAgg, check_resume_config, sim_identity, trainer_setup};

/// Arguments of `dynamite learner`.
#[derive(Debug, clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    bus: BusArgs,
    #[command(flatten)]
    config: ConfigArgs,
    /// Continue the run from its newest complete checkpoint (weights, normalizer, optimizer
    /// moments, learning rate, iteration, env steps, shuffling stream).
    #[arg(long)]
    resume: bool,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
}

/// What the learner knows of one actor.
#[derive(Debug)]
struct ActorState {
    last_heard: Instant,
    heartbeat: Heartbeat,
    last_seq: Option<u64>,
    lost: bool,
}

/// The chunk shape the run's configuration implies.
pub fn chunk_shape(cfg: &RunConfig) -> ChunkShape {
    ChunkShape {
        obs_dim: sim::OBS_DIM,
        act_dim: sim::ACT_DIM,
        n_targets: if cfg.model.kind == policy::ModelKind::Dynamite {
            cfg.model.factor_target_dims.iter().sum()
        } else {
            0
        },
        history_len: if cfg.model.uses_history() {
            cfg.model.history_len
        } else {
            0
        },
        hidden: if cfg.model.is_recurrent() { cfg.model.d_model } else { 0 },
        steps: cfg.ppo.rollout_len,
        max_envs: cfg.ppo.n_envs,
    }
}

/// The learner service.
struct Learner {
    cfg: RunConfig,
    bus: bus::Bus,
    keys: proto::keys::Keys,
    header: Header,
    expect: Expect,
    shape: ChunkShape,
    trainer: Trainer,
    dir: PathBuf,
    epoch: u64,
    latest_weights: Arc<Mutex<Vec<u8>>>,
    actors: BTreeMap<String, ActorState>,
    counters: Counters,
    carried: Vec<TrajectoryChunk>,
    metrics: std::io::BufWriter<std::fs::File>,
    /// The router link as of the last check.
    router_link: RouterLink,
    /// Clients watch their link to the router (peers may have none).
    watch_router: bool,
    /// When the actors' heartbeats and the router link were last checked. Kept across
    /// iterations: iterations shorter than the check period must not postpone the checks.
    last_liveness_check: Instant,
    /// This iteration's chunk decoding: (seconds, bytes, messages).
    ingest: (f64, u64, u64),
}

/// Runs the learner until its budget is spent or it is stopped.
pub fn run(args: &LearnerArgs) -> anyhow::Result<()> {
    let cfg = args.config.resolve_run()?;
    if cfg.sim.task.randomization_curriculum.enabled {
        // The actors sample the dynamics; they would need the scale with every weights message.
        anyhow::bail!(
            "invalid config `task.randomization_curriculum.enabled` = true: the distributed learner \
             does not broadcast the curriculum's scale yet; allowed here: false (use `dynamite train`)"
        );
    }
    let dir = args.runs_dir.join(&args.bus.run);
    let sim_id = sim_identity(&args.config);
    let setup = trainer_setup(&cfg, &sim_id);
    let trainer = if args.resume {
        check_resume_config(&cfg, &dir)?;
        let stem = latest_checkpoint(&dir.join("ckpt"))?
            .with_context(|| format!("no complete checkpoint in {}", dir.join("ckpt").display()))?;
        Trainer::resume(setup, &stem)?.0
    } else {
        std::fs::create_dir_all(dir.join("ckpt")).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.toml"), cfg.to_toml()?).context("writing config.toml")?;
        Trainer::new(setup)?
    };
    let keys = args.bus.keys()?;
    let bus = args.bus.open()?;
    let header = Header::new(&args.bus.run, cfg.config_hash()?);
    let spec = RunSpec {
        header: Some(header.clone()),
        config_toml: cfg.to_toml()?,
        sim_preset: sim_id,
        obs_dim: sim::OBS_DIM as u32,
        act_dim: sim::ACT_DIM as u32,
        n_envs: cfg.ppo.n_envs as u32,
        rollout_len: cfg.ppo.rollout_len as u32,
        max_policy_lag: cfg.dist.max_policy_lag as u32,
    }
    .encode_to_vec();
    let _spec_served = bus.serve(&keys.spec(), move |_| Some(spec.clone()))?;
    let latest_weights = Arc::new(Mutex::new(Vec::new()));
    let lw = latest_weights.clone();
    let _weights_served = bus.serve(&keys.weights_latest(), move |_| {
        lw.lock().ok().map(|w| w.clone()).filter(|w| !w.is_empty())
    })?;
    let (ckpt_dir, ckpt_header) = (dir.join("ckpt"), header.clone());
    let _ckpt_served = bus.serve(&keys.ckpt_bytes_all(), move |key| {
        let version: u64 = key.rsplit('/').next()?.parse().ok()?;
        checkpoint_bytes(&ckpt_dir, version, &ckpt_header)
    })?;
    // A resumed run appends to the metrics of the iterations before it.
    let metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(args.resume)
        .write(true)
        .truncate(!args.resume)
        .open(dir.join("metrics.jsonl"))?;
    let epoch = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    // The routers reached at start-up: a router lost before the first link check is a loss.
    let router_link = RouterLink::starting_with(bus.router_ids());
    let mut learner = Learner {
        expect: expect(&args.bus.run, &cfg)?,
        shape: chunk_shape(&cfg),
        cfg,
        bus,
        keys,
        header,
        trainer,
        dir,
        epoch,
        latest_weights,
        actors: BTreeMap::new(),
        counters: Counters::default(),
        carried: Vec::new(),
        metrics: std::io::BufWriter::new(metrics_file),
        router_link,
        watch_router: args.bus.mode == bus::Mode::Client,
        last_liveness_check: Instant::now(),
        ingest: (0.0, 0, 0),
    };
    learner.run_loop()
}

/// A checkpoint's files as a `CheckpointBytes` message.
fn checkpoint_bytes(ckpt_dir: &std::path::Path, version: u64, header: &Header) -> Option<Vec<u8>> {
    let (weights, sidecar) = policy::checkpoint::model_paths(&ckpt_dir.join(format!("v{version:06}")));
    let safetensors = std::fs::read(weights).ok()?;
    let meta_json = std::fs::read_to_string(sidecar).ok()?;
    Some(
        CheckpointBytes {
            header: Some(header.clone()),
            version,
            checksum: proto::fnv1a64(&safetensors),
            safetensors,
            meta_json,
        }
        .encode_to_vec(),
    )
}

impl Learner {
    fn run_loop(&mut self) -> anyhow::Result<()> {
        let chunks = self.bus.subscribe(&self.keys.traj_all(), 4096)?;
        let heartbeats = self.bus.subscribe(&self.keys.heartbeat_all(), 4096)?;
        let evaluator = self.bus.subscribe(&self.keys.metrics("evaluator"), 256)?;
        announce_ready("learner", &format!("iteration {}", self.trainer.iteration()));
        let start = Instant::now();
        let mut evaluated = 0u64;
        let mut evaluator_seen = false;
        let mut last_saved = self.trainer.iteration();
        while self.trainer.iteration() < self.cfg.train.iterations && !stopping() {
            if self.cfg.train.minutes > 0.0 && start.elapsed().as_secs_f64() > self.cfg.train.minutes * 60.0 {
                break;
            }
            let t_iter = Instant::now();
            let Some(batch) = self.gather(&chunks, &heartbeats)? else {
                break;
            };
            while let Some(m) = evaluator.try_recv() {
                evaluator_seen = true;
                if let Ok(m) = decode_for_run::<Metrics>(&m.bytes, &self.expect) {
                    evaluated = evaluated.max(m.iteration);
                }
            }
            self.update(&batch, t_iter, start)?;
            let it = self.trainer.iteration();
            if it.is_multiple_of(self.cfg.train.checkpoint_every) {
                self.checkpoint()?;
                last_saved = it;
            }
        }
        if last_saved != self.trainer.iteration() || self.trainer.iteration() == 0 {
            self.checkpoint()?;
        }
        let final_version = self.trainer.iteration();
        let control = RunControl {
            header: Some(self.header.clone()),
            kind: proto::run_control::Kind::Finished as i32,
            final_version,
        };
        self.bus.put(&self.keys.control(), control.encode_to_vec())?;
        tracing::info!("finished at iteration {final_version}");
        // Keep serving checkpoints until the evaluator has reported the final version.
        let linger = Instant::now();
        while evaluator_seen && evaluated < final_version && linger.elapsed().as_secs_f64() < self.cfg.dist.linger_s {
            if stopping() && linger.elapsed().as_secs_f64() > 5.0 {
                break;
            }
            if let Some(m) = evaluator.recv_timeout(Duration::from_millis(200))
                && let Ok(m) = decode_for_run::<Metrics>(&m.bytes, &self.expect)
            {
                evaluated = evaluated.max(m.iteration);
            }
        }
        println!("finished learner iteration {final_version}");
        Ok(())
    }

    fn weights_message(&self, round: u32) -> anyhow::Result<Vec<u8>> {
        let w = weights_message(
            self.trainer.model(),
            self.trainer.normalizer(),
            self.trainer.iteration(),
            &self.header,
            (self.epoch, round),
        )?;
        Ok(w.encode_to_vec())
    }

    fn publish_weights(&mut self, round: u32) -> anyhow::Result<()> {
        let bytes = self.weights_message(round)?;
        if let Ok(mut w) = self.latest_weights.lock() {
            *w = bytes.clone();
        }
        self.bus.put(&self.keys.weights(), bytes)?;
        Ok(())
    }

    fn reject(&mut self, what: &str, err: &proto::DecodeError) {
        self.counters.add(&format!("rejected_{}", err.kind()), 1);
        tracing::warn!("rejected {what}: {err}");
    }

    fn on_heartbeat(&mut self, msg: &bus::Message) {
        let hb = match decode_for_run::<Heartbeat>(&msg.bytes, &self.expect) {
            Ok(hb) => hb,
            Err(e) => return self.reject("heartbeat", &e),
        };
        if !proto::keys::valid_id(&hb.actor_id) || !msg.key.ends_with(&format!("/{}", hb.actor_id)) {
            self.counters.add("rejected_invalid", 1);
            tracing::warn!("rejected heartbeat: actor id {:?} on {}", hb.actor_id, msg.key);
            return;
        }
        match self.actors.get_mut(&hb.actor_id) {
            Some(a) => {
                if a.lost {
                    a.lost = false;
                    self.counters.add("actors_rejoined", 1);
                    tracing::info!("actor {} is back", hb.actor_id);
                }
                a.last_heard = Instant::now();
                a.heartbeat = hb;
            }
            None => {
                self.counters.add("actors_joined", 1);
                tracing::info!("actor {} joined ({} envs)", hb.actor_id, hb.n_envs);
                self.actors.insert(
                    hb.actor_id.clone(),
                    ActorState {
                        last_heard: Instant::now(),
                        heartbeat: hb,
                        last_seq: None,
                        lost: false,
                    },
                );
            }
        }
    }

    fn mark_lost_actors(&mut self) {
        let limit = self.cfg.dist.heartbeat_s * f64::from(self.cfg.dist.missed_heartbeats);
        for (id, a) in &mut self.actors {
            if !a.lost && a.last_heard.elapsed().as_secs_f64() > limit {
                a.lost = true;
                self.counters.add("actors_lost", 1);
                tracing::warn!(
                    "actor {id} missed {} heartbeats: dropped from the iteration",
                    self.cfg.dist.missed_heartbeats
                );
            }
        }
    }

    /// Counts router links lost and regained (see [`RouterLink`]).
    fn check_connection(&mut self) {
        if !self.watch_router {
            return;
        }
        let change = self.router_link.update(self.bus.router_ids());
        if change.lost {
            self.counters.add("bus_disconnects", 1);
            tracing::warn!("lost the router");
        }
        if change.regained {
            self.counters.add("bus_reconnects", 1);
            tracing::info!("router reconnected");
        }
    }

    /// Checks a chunk's sequence number and version; returns whether it may be used.
    fn admit(&mut self, c: &TrajectoryChunk) -> bool {
        let current = self.trainer.iteration();
        if c.policy_version > current {
            self.counters.add("rejected_future_version", 1);
            tracing::warn!(
                "chunk {} from {} claims version {} > {current}",
                c.seq,
                c.actor_id,
                c.policy_version
            );
            return false;
        }
        let a = self.actors.entry(c.actor_id.clone()).or_insert_with(|| ActorState {
            last_heard: Instant::now(),
            heartbeat: Heartbeat::default(),
            last_seq: None,
            lost: false,
        });
        a.last_heard = Instant::now();
        match a.last_seq {
            Some(last) if c.seq > last + 1 => {
                let gap = c.seq - last - 1;
                self.counters.add("chunks_lost", gap);
                tracing::warn!("{} chunks of {} lost (seq {} after {last})", gap, c.actor_id, c.seq);
            }
            Some(last) if c.seq <= last => {
                // Sequence numbers restart with the process.
                self.counters.add("actor_restarts", 1);
                tracing::info!("actor {} restarted (seq {} after {last})", c.actor_id, c.seq);
            }
            _ => {}
        }
        a.last_seq = Some(c.seq);
        if current - c.policy_version > self.cfg.dist.max_policy_lag {
            self.counters.add("chunks_stale", 1);
            return false;
        }
        true
    }

    /// Waits for one iteration's chunks; `None` if stopped before any arrived.
    fn gather(
        &mut self,
        chunks: &bus::Subscription,
        heartbeats: &bus::Subscription,
    ) -> anyhow::Result<Option<Vec<TrajectoryChunk>>> {
        let mut round = 0u32;
        self.publish_weights(round)?;
        let target = self.cfg.ppo.n_envs;
        let t0 = Instant::now();
        let mut pending: Vec<TrajectoryChunk> = std::mem::take(&mut self.carried)
            .into_iter()
            .filter(|c| self.trainer.iteration() - c.policy_version <= self.cfg.dist.max_policy_lag)
            .collect();
        loop {
            while let Some(m) = heartbeats.try_recv() {
                self.on_heartbeat(&m);
            }
            if self.last_liveness_check.elapsed() > Duration::from_millis(500) {
                self.mark_lost_actors();
                self.check_connection();
                self.last_liveness_check = Instant::now();
            }
            if let Some(m) = chunks.recv_timeout(Duration::from_millis(20)) {
                let t_decode = Instant::now();
                let decoded = decode_chunk(&m.bytes, &self.expect, &self.shape);
                self.ingest.0 += t_decode.elapsed().as_secs_f64();
                self.ingest.1 += m.bytes.len() as u64;
                self.ingest.2 += 1;
                match decoded {
                    Err(e) => self.reject("chunk", &e),
                    Ok(c) if !m.key.ends_with(&format!("/{}", c.actor_id)) => {
                        self.counters.add("rejected_invalid", 1);
                        tracing::warn!("rejected chunk: actor id {:?} published on {}", c.actor_id, m.key);
                    }
                    Ok(c) => {
                        if self.admit(&c) {
                            let columns_taken = pending.iter().any(|p| {
                                p.env_offset < c.env_offset + c.n_envs && c.env_offset < p.env_offset + p.n_envs
                            });
                            if columns_taken {
                                if self.cfg.dist.max_policy_lag > 0 {
                                    self.carried.push(c);
                                    self.counters.add("chunks_carried", 1);
                                } else {
                                    self.counters.add("chunks_surplus", 1);
                                }
                            } else {
                                pending.push(c);
                            }
                        }
                    }
                }
            }
            let envs: usize = pending.iter().map(|c| c.n_envs as usize).sum();
            if envs >= target {
                break;
            }
            let live: Vec<&String> = self.actors.iter().filter(|(_, a)| !a.lost).map(|(k, _)| k).collect();
            let someone_lost = self.actors.values().any(|a| a.lost);
            let all_live_in = !live.is_empty() && live.iter().all(|id| pending.iter().any(|c| &&c.actor_id == id));
            if !pending.is_empty() && someone_lost && all_live_in {
                self.counters.add("iterations_short", 1);
                break;
            }
            let waited = t0.elapsed().as_secs_f64();
            if !pending.is_empty() && waited > self.cfg.dist.iteration_timeout_s {
                self.counters.add("iterations_timed_out", 1);
                tracing::warn!("iteration proceeds after {waited:.0} s with {envs} of {target} env columns");
                break;
            }
            if waited > self.cfg.dist.resend_after_s * f64::from(round + 1) {
                round += 1;
                self.counters.add("weights_resent", 1);
                self.publish_weights(round)?;
            }
            if stopping() {
                return Ok(None);
            }
        }
        Ok(Some(pending))
    }

    fn update(&mut self, batch: &[TrajectoryChunk], t_iter: Instant, start: Instant) -> anyhow::Result<()> {
        let refs: Vec<&TrajectoryChunk> = batch.iter().collect();
        let history_len = self.shape.history_len;
        let assembled = learner::ingest::assemble(&refs, history_len, sim::OBS_DIM, sim::ACT_DIM);
        let t_wait = t_iter.elapsed().as_secs_f64();
        let report = self.trainer.update(&assembled.storage, &assembled.last_values)?;
        let mut agg = EpisodeAgg::default();
        for c in batch {
            for ep in &c.episodes {
                agg.add_parts(
                    ep.total_reward,
                    ep.length,
                    ep.terminated,
                    ep.diverged,
                    ep.tracking_error_xy,
                    ep.terms.iter().map(|(k, v)| (k.as_str(), *v)),
                );
            }
        }
        let (sim_s, inf_s): (f64, f64) = batch
            .iter()
            .map(|c| (c.sim_seconds, c.inference_seconds))
            .fold((0.0, 0.0), |a, b| (a.0.max(b.0), a.1.max(b.1)));
        let contributors: Vec<&str> = batch.iter().map(|c| c.actor_id.as_str()).collect();
        let mut line = crate::train::metrics_line(
            &self.trainer,
            &report,
            &agg,
            (sim_s, inf_s, t_iter.elapsed().as_secs_f64()),
            start.elapsed().as_secs_f64(),
            batch.iter().map(|c| c.diverged_total).sum(),
        );
        line["time_waiting_s"] = json!(t_wait);
        let (secs, bytes, msgs) = std::mem::take(&mut self.ingest);
        line["ingest"] = json!({
            "messages": msgs, "bytes": bytes, "decode_s": secs,
            "mb_per_s": if secs > 0.0 { bytes as f64 / secs / 1e6 } else { 0.0 },
        });
        let actors: serde_json::Map<String, serde_json::Value> = self
            .actors
            .iter()
            .map(|(id, a)| {
                (
                    id.clone(),
                    json!({
                        "envs": a.heartbeat.n_envs, "env_steps_per_s": a.heartbeat.env_steps_per_s,
                        "version": a.heartbeat.policy_version, "lag": a.heartbeat.lag, "lost": a.lost,
                        "weights_latency_ms": a.heartbeat.weights_latency_ms,
                    }),
                )
            })
            .collect();
        line["bus"] = json!({
            "contributors": contributors, "actors": actors, "counters": self.counters.0,
            "actors_live": self.actors.values().filter(|a| !a.lost).count(),
        });
        writeln!(self.metrics, "{line}")?;
        self.metrics.flush()?;
        self.publish_metrics(&line)?;
        Ok(())
    }

    fn publish_metrics(&self, line: &serde_json::Value) -> anyhow::Result<()> {
        let mut scalars = BTreeMap::new();
        flatten("", line, &mut scalars);
        let msg = Metrics {
            header: Some(self.header.clone()),
            source: "learner".into(),
            iteration: self.trainer.iteration(),
            env_steps: self.trainer.env_steps(),
            scalars: scalars.into_iter().collect(),
            json: line.to_string(),
        };
        self.bus.put(&self.keys.metrics("learner"), msg.encode_to_vec())?;
        Ok(())
    }

    fn checkpoint(&mut self) -> anyhow::Result<()> {
        let stem = self.trainer.save(&self.dir.join("ckpt"), serde_json::Value::Null)?;
        let bytes = std::fs::read(policy::checkpoint::model_paths(&stem).0)?;
        let announce = CheckpointAnnounce {
            header: Some(self.header.clone()),
            version: self.trainer.iteration(),
            env_steps: self.trainer.env_steps(),
            checksum: proto::fnv1a64(&bytes),
            size_bytes: bytes.len() as u64,
        };
        self.bus.put(&self.keys.ckpt_announce(), announce.encode_to_vec())?;
        Ok(())
    }
}

/// The weights message of `model` at `version`, with the normalizer frozen for it;
/// `(epoch, round)` identify the learner process and the re-send.
pub fn weights_message(
    model: &policy::ActorCritic,
    normalizer: &policy::ObsNormalizer,
    version: u64,
    header: &Header,
    (epoch, round): (u64, u32),
) -> anyhow::Result<Weights> {
    let safetensors = policy::checkpoint::weights_bytes(model)?;
    Ok(Weights {
        header: Some(header.clone()),
        version,
        checksum: proto::fnv1a64(&safetensors),
        safetensors,
        model_json: serde_json::to_string(model.config())?,
        normalizer_json: serde_json::to_string(normalizer)?,
        learner_epoch: epoch,
        round,
        sent_unix_ns: unix_ns(),
    })
}

/// Wall-clock time in Unix nanoseconds.
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Numeric leaves of a JSON value as `a/b/c` keys.
pub fn flatten(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, f64>) {
    match v {
        serde_json::Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                out.insert(prefix.to_string(), x);
            }
        }
        serde_json::Value::Bool(b) => {
            out.insert(prefix.to_string(), f64::from(u8::from(*b)));
        }
        serde_json::Value::Object(m) => {
            for (k, v) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                flatten(&key, v, out);
            }
        }
        _ => {}
    }
}

/// The routers a client was linked to at its last check, by identity. Comparing identities
/// rather than only "is one up" matters: a router restarted within one check period (loopback
/// reconnects take milliseconds) is a lost link and a new one, though a router is up at both
/// checks.
#[derive(Debug, Default)]
struct RouterLink {
    routers: Vec<String>,
    /// A link was lost and no new one has come up since.
    awaiting_reconnect: bool,
}

/// What one check saw.
#[derive(Debug, PartialEq, Eq)]
struct LinkChange {
    lost: bool,
    regained: bool,
}

impl RouterLink {
    /// The link as first seen.
    fn starting_with(routers: Vec<String>) -> Self {
        Self {
            routers,
            awaiting_reconnect: false,
        }
    }

    /// Records the routers seen now (see [`bus::Bus::router_ids`]).
    fn update(&mut self, now: Vec<String>) -> LinkChange {
        let lost = self.routers.iter().any(|r| !now.contains(r));
        let gained = now.iter().any(|r| !self.routers.contains(r));
        self.awaiting_reconnect |= lost;
        let regained = gained && self.awaiting_reconnect;
        if regained {
            self.awaiting_reconnect = false;
        }
        self.routers = now;
        LinkChange { lost, regained }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ids(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    fn change(lost: bool, regained: bool) -> LinkChange {
        LinkChange { lost, regained }
    }

    #[test]
    fn the_first_link_is_not_a_reconnect() {
        let mut link = RouterLink::default();
        assert_eq!(link.update(ids(&[])), change(false, false));
        assert_eq!(link.update(ids(&["a"])), change(false, false));
        assert_eq!(link.update(ids(&["a"])), change(false, false));
    }

    #[test]
    fn a_router_gone_then_back_is_one_loss_and_one_reconnect() {
        let mut link = RouterLink::default();
        link.update(ids(&["a"]));
        assert_eq!(link.update(ids(&[])), change(true, false));
        assert_eq!(link.update(ids(&[])), change(false, false));
        assert_eq!(link.update(ids(&["b"])), change(false, true));
        assert_eq!(link.update(ids(&["b"])), change(false, false));
    }

    #[test]
    fn a_router_lost_before_the_first_check_is_counted() {
        let mut link = RouterLink::starting_with(ids(&["a"]));
        assert_eq!(link.update(ids(&[])), change(true, false));
        assert_eq!(link.update(ids(&["b"])), change(false, true));
    }

    #[test]
    fn a_restart_between_two_checks_is_still_counted() {
        let mut link = RouterLink::default();
        link.update(ids(&["a"]));
        assert_eq!(link.update(ids(&["b"])), change(true, true));
    }
}
