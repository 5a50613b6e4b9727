//! The learner service (`dynamite learner`): collects trajectory chunks from the bus until the batch target is met,
//! runs the PPO + aux update, broadcasts weights (and answers `weights/latest`), serves the
//! run's configuration, writes and announces checkpoints, and publishes metrics.
//!
//! Synchronous mode (`dist.max_policy_lag = 0`, the default) waits for `ppo.n_envs` env columns
//! produced by the current weights; an actor that misses `dist.missed_heartbeats` heartbeats is
//! dropped from the iteration, and after `dist.iteration_timeout_s` the iteration proceeds with
//! what arrived. Every rejected, stale, surplus or lost chunk is counted.
//!
//! Actor processes join on `join/<token>` and are given a slot of env columns
//! ([`crate::slots`]); chunks and heartbeats count only from a slot's holder.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use prost::Message;
use proto::counter::{Counter, Counters};
use proto::validate::{ChunkShape, Expect, Magnitudes, decode_chunk, decode_for_run};
use proto::{
    CheckpointAnnounce, CheckpointBytes, Header, Heartbeat, JoinReply, JoinRequest, Metrics, RunControl, RunSpec,
    TrajectoryChunk,
};
use serde_json::json;

use anyhow::Context;
use bus::{Bus, Shutdown, announce_ready};
use proto::keys::Keys;
use spec::RunConfig;

use crate::admission::{Admission, AdmissionRules, Completion, Event, IterationGate, Step};
use crate::metrics::{ActorReport, BusReport, EpisodeAgg, Ingest, metrics_line};
use crate::slots::{Join, Slots, slot_of};
use crate::{Trainer, TrainerSetup};
use proto::scalars::scalars;

/// Where and how a learner runs (its configuration aside).
#[derive(Debug, Clone)]
pub struct LearnerRun {
    /// The run id.
    pub run: String,
    /// The run's directory: `config.toml`, `metrics.jsonl`, `ckpt/`.
    pub dir: PathBuf,
    /// Continue from the newest complete checkpoint (weights, normalizer, optimizer moments,
    /// learning rate, iteration, env steps, shuffling stream).
    pub resume: bool,
    /// The simulation identity checkpoints carry (`task/gains/rewards`).
    pub sim_identity: String,
    /// Whether to watch the link to the router (clients have one; peers may not).
    pub watch_router: bool,
    /// The build that writes the metrics (`build` in each line).
    pub build: String,
}

/// The chunk shape the run's configuration implies.
pub fn chunk_shape(cfg: &RunConfig) -> ChunkShape {
    ChunkShape {
        obs_dim: cfg.model.obs_dim,
        act_dim: cfg.model.act_dim,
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
        bounds: chunk_bounds(&cfg.sim, cfg.ppo.gamma),
    }
}

/// The magnitudes a chunk of the run can carry: the envs' bounds (`sim::bounds`); for the
/// policy's actions and means (raw samples, not clipped) ten times the clip the robot acts on
/// (a policy acting ten times beyond what reaches the motors has left the task); for the critic
/// ten times the largest discounted return (a value net may overshoot its targets, never by
/// orders of magnitude).
pub fn chunk_bounds(sim_cfg: &sim::SimConfig, gamma: f32) -> Magnitudes {
    let env = sim::bounds::Bounds::of(sim_cfg, &sim::robot::bundled_g1());
    let largest_return = env.step_reward / (1.0 - gamma);
    Magnitudes {
        obs: env.observation.to_vec(),
        action: 10.0 * env.action,
        reward: env.step_reward,
        value: 10.0 * largest_return,
        target: env.target.to_vec(),
        // The cell state moves by at most 1 a step and restarts with each episode.
        cell: sim_cfg.episode_steps() as f32,
    }
}

/// The admission rules of the run's configuration.
fn admission_rules(cfg: &RunConfig) -> AdmissionRules {
    let d = &cfg.dist;
    AdmissionRules {
        target_envs: cfg.ppo.n_envs,
        max_policy_lag: d.max_policy_lag,
        actor_timeout: Duration::from_secs_f64(d.heartbeat_s * f64::from(d.missed_heartbeats)),
        iteration_timeout: Duration::from_secs_f64(d.iteration_timeout_s),
        resend_after: Duration::from_secs_f64(d.resend_after_s),
        missing_chunk_grace: Duration::from_secs_f64(2.0 * d.heartbeat_s),
        // Room for every actor the batch needs and as many again (restarts under new ids,
        // spares), and no more.
        max_actors: 2 * cfg.ppo.n_envs.div_ceil(d.envs_per_actor(cfg.ppo.n_envs)),
    }
}

/// The learner service.
struct Learner {
    cfg: RunConfig,
    bus: Bus,
    keys: Keys,
    header: Header,
    expect: Expect,
    shape: ChunkShape,
    trainer: Trainer,
    dir: PathBuf,
    epoch: u64,
    latest_weights: Arc<Mutex<Vec<u8>>>,
    /// Which actor process holds which env columns (shared with the join queryable).
    slots: Arc<Mutex<Slots>>,
    /// Joins refused since the metrics last took them (counted by the join queryable).
    joins_refused: Arc<AtomicU64>,
    /// Which chunks make each iteration (the admission rules, with the actors and counters).
    gate: IterationGate,
    /// Set when the service is asked to stop.
    shutdown: bus::Shutdown,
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
    /// The build, for the metrics lines.
    build: String,
    /// The randomization curriculum's scale for the next rollouts: sent with the weights, widened
    /// after each qualifying iteration, saved with every checkpoint.
    randomization_scale: f32,
    /// Bounds the warnings about dropped messages (every drop is counted regardless).
    rejection_log: LogBudget,
}

/// A bounded rate of log lines: at most `PER_WINDOW` per `WINDOW`, then one line saying how
/// many were left out, so that a flood of bad messages cannot flood the log.
#[derive(Debug)]
struct LogBudget {
    window_start: Instant,
    logged: u32,
    suppressed: u64,
}

impl LogBudget {
    const WINDOW: Duration = Duration::from_secs(10);
    const PER_WINDOW: u32 = 20;

    fn new(now: Instant) -> Self {
        Self {
            window_start: now,
            logged: 0,
            suppressed: 0,
        }
    }

    /// Whether a line may be logged at `now` (each refusal is remembered for the summary).
    fn allow(&mut self, now: Instant) -> bool {
        if now.saturating_duration_since(self.window_start) >= Self::WINDOW {
            if self.suppressed > 0 {
                tracing::warn!(
                    "{} more dropped messages in the last {} s were not logged (the counters have them all)",
                    self.suppressed,
                    Self::WINDOW.as_secs()
                );
            }
            *self = Self::new(now);
        }
        if self.logged < Self::PER_WINDOW {
            self.logged += 1;
            true
        } else {
            self.suppressed += 1;
            false
        }
    }
}

/// Runs the learner of `cfg` on `bus` until its budget is spent or `shutdown` is requested.
pub fn run(bus: Bus, keys: Keys, cfg: RunConfig, at: LearnerRun, shutdown: &Shutdown) -> anyhow::Result<()> {
    let dir = at.dir.clone();
    let sim_id = at.sim_identity.clone();
    let setup = TrainerSetup::for_run(&cfg, &sim_id);
    let mut randomization_scale = cfg.sim.task.randomization_curriculum.initial_scale();
    let mut counters = Counters::default();
    let trainer = if at.resume {
        let resumed = crate::trainer::resume_run(&cfg, &dir, setup)?;
        if let Some(scale) = crate::trainer::saved_randomization_scale(&resumed.extra) {
            randomization_scale = scale;
        }
        counters = saved_counters(&resumed.extra);
        counters.add(Counter::LearnerResumes, 1);
        resumed.trainer
    } else {
        crate::trainer::start_run(&cfg, &dir, setup)?
    };
    let header = Header::new(&at.run, cfg.config_hash()?);
    let spec = RunSpec {
        header: Some(header.clone()),
        config_toml: cfg.to_toml()?,
        sim_preset: sim_id,
        obs_dim: cfg.model.obs_dim as u32,
        act_dim: cfg.model.act_dim as u32,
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
    let epoch = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    let rules = admission_rules(&cfg);
    let slots = Arc::new(Mutex::new(Slots::new(
        cfg.ppo.n_envs,
        cfg.dist.envs_per_actor(cfg.ppo.n_envs),
        rules.actor_timeout,
    )));
    let joins_refused = Arc::new(AtomicU64::new(0));
    let (js, jr, jexpect, jheader) = (
        slots.clone(),
        joins_refused.clone(),
        cfg.expect(&at.run)?,
        header.clone(),
    );
    let _join_served = bus.serve_requests(&keys.join_all(), move |key, payload| {
        let reply = join_reply(&js, &jexpect, &jheader, epoch, key, payload);
        if !reply.admitted {
            jr.fetch_add(1, Ordering::Relaxed);
        }
        Some(reply.encode_to_vec())
    })?;
    let (ckpt_dir, ckpt_header) = (dir.join("ckpt"), header.clone());
    let _ckpt_served = bus.serve(&keys.ckpt_bytes_all(), move |key| {
        let version: u64 = key.rsplit('/').next()?.parse().ok()?;
        checkpoint_bytes(&ckpt_dir, version, &ckpt_header)
    })?;
    // A resumed run appends to the metrics of the iterations before it, the lines of a stopped
    // tail past the checkpoint set aside as `dynamite train` does.
    if at.resume {
        crate::metrics::set_aside_metrics_after(&dir.join("metrics.jsonl"), trainer.iteration() + 1)?;
    }
    let metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(at.resume)
        .write(true)
        .truncate(!at.resume)
        .open(dir.join("metrics.jsonl"))
        .with_context(|| format!("opening {}", dir.join("metrics.jsonl").display()))?;
    // The routers reached at start-up: a router lost before the first link check is a loss.
    let router_link = RouterLink::starting_with(bus.router_ids());
    let mut gate = IterationGate::new(rules, Instant::now());
    *gate.counters_mut() = counters;
    let mut learner = Learner {
        randomization_scale,
        expect: cfg.expect(&at.run)?,
        shape: chunk_shape(&cfg),
        cfg,
        bus,
        keys,
        header,
        trainer,
        dir,
        epoch,
        latest_weights,
        slots,
        joins_refused,
        gate,
        shutdown: shutdown.clone(),
        metrics: std::io::BufWriter::new(metrics_file),
        router_link,
        watch_router: at.watch_router,
        build: at.build,
        last_liveness_check: Instant::now(),
        ingest: (0.0, 0, 0),
        rejection_log: LogBudget::new(Instant::now()),
    };
    let result = learner.run_loop();
    if let Err(e) = &result {
        // Every exit announces the finish, so that actors and the evaluator do not wait for a
        // learner that is gone; the newest complete checkpoint is the final version.
        tracing::error!("the learner stops on an error: {e:#}");
        learner.announce_finished();
    }
    result
}

/// The answer to an actor's join query on `key` with `payload` (a `JoinRequest` whose token
/// the key names): a slot, or a refusal saying why.
fn join_reply(
    slots: &Mutex<Slots>,
    expect: &Expect,
    header: &Header,
    epoch: u64,
    key: &str,
    payload: &[u8],
) -> JoinReply {
    let refuse = |why: String| JoinReply {
        header: Some(header.clone()),
        admitted: false,
        learner_epoch: epoch,
        refusal: why,
        ..Default::default()
    };
    let request = match decode_for_run::<JoinRequest>(payload, expect) {
        Ok(r) => r,
        Err(e) => return refuse(format!("join request: {e}")),
    };
    if !key.ends_with(&format!("/{:016x}", request.instance)) {
        return refuse(format!("the request's token is not the one {key} names"));
    }
    let Ok(mut slots) = slots.lock() else {
        return refuse("the learner's slot table is unavailable".into());
    };
    let wanted = usize::try_from(request.wanted_index).ok();
    match slots.join(request.instance, wanted, Instant::now()) {
        Join::Admitted(k) => JoinReply {
            header: Some(header.clone()),
            admitted: true,
            index: k as u32,
            env_offset: slots.env_offset(k) as u32,
            n_envs: slots.envs_of(k) as u32,
            learner_epoch: epoch,
            refusal: String::new(),
        },
        Join::Full => refuse(format!(
            "all {} slots of env columns are held by live actors: a spare, asking again",
            slots.len()
        )),
    }
}

/// The run-total counters a checkpoint saved (`bus_counters`; none in checkpoints written before
/// they were saved, whose totals then start again from zero).
fn saved_counters(extra: &serde_json::Value) -> Counters {
    let names: BTreeMap<String, u64> = extra
        .get("bus_counters")
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .unwrap_or_default();
    let (counters, unknown) = Counters::from_names(&names);
    if !unknown.is_empty() {
        tracing::warn!("the checkpoint's counters {unknown:?} are unknown to this build: left out");
    }
    counters
}

/// A checkpoint's files as a `CheckpointBytes` message.
fn checkpoint_bytes(ckpt_dir: &std::path::Path, version: u64, header: &Header) -> Option<Vec<u8>> {
    let (weights, sidecar) = policy::checkpoint::model_paths(&crate::checkpoint_stem_of(ckpt_dir, version));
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

/// How often a learner waiting for chunks says what it waits for.
const WAIT_REPORT: Duration = Duration::from_secs(5);

impl Learner {
    fn run_loop(&mut self) -> anyhow::Result<()> {
        let chunks = self.bus.subscribe(&self.keys.traj_all(), 4096)?;
        let heartbeats = self.bus.subscribe(&self.keys.heartbeat_all(), 4096)?;
        let evaluator = self.bus.subscribe(&self.keys.metrics("evaluator"), 256)?;
        announce_ready("learner", &format!("iteration {}", self.trainer.iteration()));
        let start = Instant::now();
        let deadline =
            (self.cfg.train.minutes > 0.0).then(|| start + Duration::from_secs_f64(self.cfg.train.minutes * 60.0));
        let mut evaluated = 0u64;
        let mut evaluator_seen = false;
        let mut last_saved = self.trainer.iteration();
        while self.trainer.iteration() < self.cfg.train.iterations && !self.shutdown.requested() {
            if self.cfg.train.minutes > 0.0 && start.elapsed().as_secs_f64() > self.cfg.train.minutes * 60.0 {
                break;
            }
            let t_iter = Instant::now();
            let Some(batch) = self.gather(&chunks, &heartbeats, deadline)? else {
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
        self.announce_finished();
        tracing::info!("finished at iteration {final_version}");
        // Keep serving checkpoints until the evaluator has reported the final version.
        let linger = Instant::now();
        while evaluator_seen && evaluated < final_version && linger.elapsed().as_secs_f64() < self.cfg.dist.linger_s {
            if self.shutdown.requested() && linger.elapsed().as_secs_f64() > 5.0 {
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

    /// Tells actors and the evaluator that the run is over at the current iteration (best
    /// effort: on an error path the bus may be what failed).
    fn announce_finished(&self) {
        let control = RunControl {
            header: Some(self.header.clone()),
            kind: proto::run_control::Kind::Finished as i32,
            final_version: self.trainer.iteration(),
        };
        if let Err(e) = self.bus.put(&self.keys.control(), control.encode_to_vec()) {
            tracing::warn!("could not announce the finish: {e:#}");
        }
    }

    fn weights_message(&self, round: u32) -> anyhow::Result<Vec<u8>> {
        let w = rollout::weights_message(
            self.trainer.model(),
            self.trainer.normalizer(),
            self.trainer.iteration(),
            &self.header,
            (self.epoch, round),
            rollout::CollectWith {
                randomization_scale: self.randomization_scale,
                late_pushes: self.cfg.sim.task.pushes.late_at(self.trainer.env_steps()),
            },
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
        self.gate.counters_mut().add(Counter::rejected(err), 1);
        if self.rejection_log.allow(Instant::now()) {
            tracing::warn!("rejected {what}: {err}");
        }
    }

    fn on_heartbeat(&mut self, msg: &bus::Message) {
        let hb = match decode_for_run::<Heartbeat>(&msg.bytes, &self.expect) {
            Ok(hb) => hb,
            Err(e) => return self.reject("heartbeat", &e),
        };
        if !proto::keys::valid_id(&hb.actor_id) || !msg.key.ends_with(&format!("/{}", hb.actor_id)) {
            self.gate.counters_mut().add(Counter::Rejected("invalid"), 1);
            if self.rejection_log.allow(Instant::now()) {
                tracing::warn!("rejected heartbeat: actor id {:?} on {}", hb.actor_id, msg.key);
            }
            return;
        }
        let holder = slot_of(&hb.actor_id).is_some_and(|k| {
            self.slots
                .lock()
                .map(|mut s| s.heard(k, hb.instance, Instant::now()))
                .unwrap_or(false)
        });
        if !holder {
            self.gate.counters_mut().add(Counter::HeartbeatsUnassigned, 1);
            if self.rejection_log.allow(Instant::now()) {
                tracing::warn!(
                    "dropped heartbeat of {}: not from the holder of its env columns",
                    hb.actor_id
                );
            }
            return;
        }
        let known = self.gate.actors().get(&hb.actor_id).map(|a| a.lost);
        let id = hb.actor_id.clone();
        let envs = hb.n_envs;
        self.gate.heartbeat(hb, Instant::now());
        match (known, self.gate.actors().contains_key(&id)) {
            (Some(true), _) => tracing::info!("actor {id} is back"),
            (None, true) => tracing::info!("actor {id} joined ({envs} envs)"),
            (None, false) => {
                if self.rejection_log.allow(Instant::now()) {
                    tracing::warn!("refused actor {id}: the learner already tracks its maximum of actors, all live");
                }
            }
            (Some(false), _) => {}
        }
    }

    /// Marks silent actors lost and logs every actor the gate has marked lost since the last
    /// check (the gate counts them).
    fn mark_lost_actors(&mut self) {
        self.gate.mark_lost(Instant::now());
        for id in self.gate.take_newly_lost() {
            tracing::warn!(
                "actor {id} missed {} heartbeats: dropped from the iteration",
                self.cfg.dist.missed_heartbeats
            );
        }
    }

    /// Counts router links lost and regained (see [`RouterLink`]).
    fn check_connection(&mut self) {
        if !self.watch_router {
            return;
        }
        let change = self.router_link.update(self.bus.router_ids());
        if change.lost {
            self.gate.counters_mut().add(Counter::BusDisconnects, 1);
            tracing::warn!("lost the router");
        }
        if change.regained {
            self.gate.counters_mut().add(Counter::BusReconnects, 1);
            tracing::info!("router reconnected");
        }
    }

    /// Offers a decoded chunk to the gate, logging what is unusual about it.
    fn offer(&mut self, c: TrajectoryChunk) -> Step {
        let (actor, seq, version) = (c.actor_id.clone(), c.seq, c.policy_version);
        let last_seq = self.gate.actors().get(&actor).and_then(|a| a.last_seq);
        let now = Instant::now();
        let admission = self.gate.offer(c, now);
        if admission == Admission::FutureVersion {
            let current = self.trainer.iteration();
            if self.rejection_log.allow(now) {
                tracing::warn!("chunk {seq} from {actor} claims version {version} > {current}");
            }
        } else if admission == Admission::Refused {
            if self.rejection_log.allow(now) {
                tracing::warn!("refused chunk {seq} of actor {actor}: no place for it among the actors tracked");
            }
        } else {
            match last_seq {
                Some(last) if seq > last + 1 => {
                    tracing::warn!("{} chunks of {actor} lost (seq {seq} after {last})", seq - last - 1);
                }
                Some(last) if seq <= last => tracing::info!("actor {actor} restarted (seq {seq} after {last})"),
                _ => {}
            }
        }
        self.gate.decide(now)
    }

    /// Turns the next bus message (or its absence within 20 ms) into an event for the gate;
    /// messages that fail validation are counted and dropped here.
    fn next_chunk_step(&mut self, chunks: &bus::Subscription) -> Step {
        let Some(m) = chunks.recv_timeout(Duration::from_millis(20)) else {
            return self.gate.on(Event::Tick, Instant::now());
        };
        let t_decode = Instant::now();
        let decoded = decode_chunk(&m.bytes, &self.expect, &self.shape);
        self.ingest.0 += t_decode.elapsed().as_secs_f64();
        self.ingest.1 += m.bytes.len() as u64;
        self.ingest.2 += 1;
        match decoded {
            Err(e) => {
                self.reject("chunk", &e);
                self.gate.on(Event::Tick, Instant::now())
            }
            Ok(c) if !m.key.ends_with(&format!("/{}", c.actor_id)) => {
                self.gate.counters_mut().add(Counter::Rejected("invalid"), 1);
                if self.rejection_log.allow(Instant::now()) {
                    tracing::warn!("rejected chunk: actor id {:?} published on {}", c.actor_id, m.key);
                }
                self.gate.on(Event::Tick, Instant::now())
            }
            Ok(c) if !self.sent_by_holder(&c) => {
                self.gate.counters_mut().add(Counter::ChunksUnassigned, 1);
                if self.rejection_log.allow(Instant::now()) {
                    tracing::warn!(
                        "dropped chunk {} of {}: not from the holder of env columns {}..{}",
                        c.seq,
                        c.actor_id,
                        c.env_offset,
                        c.env_offset + c.n_envs
                    );
                }
                self.gate.on(Event::Tick, Instant::now())
            }
            Ok(c) => self.offer(c),
        }
    }

    /// Whether chunk `c` comes from the actor process that holds its actor id's slot, with that
    /// process's token, for exactly the slot's columns.
    fn sent_by_holder(&self, c: &TrajectoryChunk) -> bool {
        self.slots
            .lock()
            .map(|mut s| {
                s.admits(
                    &c.actor_id,
                    c.instance,
                    c.env_offset as usize,
                    c.n_envs as usize,
                    Instant::now(),
                )
            })
            .unwrap_or(false)
    }

    /// Waits for one iteration's chunks; `None` if stopped, or if the time budget ran out,
    /// before the batch was ready. While it waits it says, every `WAIT_REPORT`, what for.
    fn gather(
        &mut self,
        chunks: &bus::Subscription,
        heartbeats: &bus::Subscription,
        deadline: Option<Instant>,
    ) -> anyhow::Result<Option<Vec<TrajectoryChunk>>> {
        self.publish_weights(0)?;
        self.gate.begin(self.trainer.iteration(), Instant::now());
        let mut last_report = Instant::now();
        loop {
            if deadline.is_some_and(|d| Instant::now() >= d) {
                tracing::warn!(
                    "the time budget ran out while waiting for iteration {}: {} of {} env columns arrived",
                    self.trainer.iteration() + 1,
                    self.gate.pending_envs(),
                    self.cfg.ppo.n_envs
                );
                return Ok(None);
            }
            if last_report.elapsed() >= WAIT_REPORT {
                self.report_waiting();
                last_report = Instant::now();
            }
            while let Some(m) = heartbeats.try_recv() {
                self.on_heartbeat(&m);
            }
            if self.last_liveness_check.elapsed() > Duration::from_millis(500) {
                self.mark_lost_actors();
                self.check_connection();
                self.last_liveness_check = Instant::now();
            }
            let step = if self.shutdown.requested() {
                self.gate.on(Event::Stop, Instant::now())
            } else {
                self.next_chunk_step(chunks)
            };
            match step {
                Step::Wait => {}
                Step::Resend { round } => self.publish_weights(round)?,
                Step::Ready(completion) => {
                    if completion == Completion::TimedOut {
                        tracing::warn!(
                            "iteration proceeds after its timeout with {} of {} env columns",
                            self.gate.pending_envs(),
                            self.cfg.ppo.n_envs
                        );
                    }
                    return Ok(Some(self.gate.take_batch()));
                }
                Step::Stopped => return Ok(None),
            }
        }
    }

    /// Logs what the iteration waits for: the env columns in, and the actors live and lost.
    fn report_waiting(&self) {
        let (live, lost): (Vec<&String>, Vec<&String>) = {
            let (l, g): (Vec<_>, Vec<_>) = self.gate.actors().iter().partition(|(_, a)| !a.lost);
            (
                l.into_iter().map(|(id, _)| id).collect(),
                g.into_iter().map(|(id, _)| id).collect(),
            )
        };
        tracing::info!(
            "waiting for iteration {}: {} of {} env columns; actors live {:?}, lost {:?}",
            self.trainer.iteration() + 1,
            self.gate.pending_envs(),
            self.cfg.ppo.n_envs,
            live,
            lost
        );
    }

    fn update(&mut self, batch: &[TrajectoryChunk], t_iter: Instant, start: Instant) -> anyhow::Result<()> {
        let refused = self.joins_refused.swap(0, Ordering::Relaxed);
        self.gate.counters_mut().add(Counter::JoinsRefused, refused);
        let refs: Vec<&TrajectoryChunk> = batch.iter().collect();
        let history_len = self.shape.history_len;
        let assembled = crate::ingest::assemble(&refs, history_len, self.cfg.model.obs_dim, self.cfg.model.act_dim);
        let t_wait = t_iter.elapsed().as_secs_f64();
        // The push regime the weights were broadcast with, which the actors collected with.
        let late_pushes = self.cfg.sim.task.pushes.late_at(self.trainer.env_steps());
        // At the scale the weights were broadcast with, which the actors collected at.
        let report = self
            .trainer
            .update(&assembled.storage, &assembled.last_values, self.randomization_scale)?;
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
        let mut line = metrics_line(
            &self.trainer,
            &report,
            &agg,
            (sim_s, inf_s, t_iter.elapsed().as_secs_f64()),
            start.elapsed().as_secs_f64(),
            batch.iter().map(|c| c.diverged_total).sum(),
            &self.build,
        );
        line.time_waiting_s = Some(t_wait);
        line.randomization_scale = Some(self.randomization_scale);
        line.late_pushes = self.cfg.sim.task.pushes.late.map(|_| late_pushes);
        self.randomization_scale = agg.next_randomization_scale(&self.cfg, self.randomization_scale);
        let (secs, bytes, msgs) = std::mem::take(&mut self.ingest);
        line.ingest = Some(Ingest {
            messages: msgs,
            bytes,
            decode_s: secs,
            mb_per_s: if secs > 0.0 { bytes as f64 / secs / 1e6 } else { 0.0 },
        });
        let actors = self
            .gate
            .actors()
            .iter()
            .map(|(id, a)| {
                let report = ActorReport {
                    envs: a.heartbeat.n_envs,
                    env_steps_per_s: a.heartbeat.env_steps_per_s,
                    version: a.heartbeat.policy_version,
                    lag: a.heartbeat.lag,
                    lost: a.lost,
                    weights_latency_ms: a.heartbeat.weights_latency_ms,
                };
                (id.clone(), report)
            })
            .collect();
        let (spares, slot_takeovers) = self
            .slots
            .lock()
            .map(|s| (s.spares(Instant::now()), s.takeovers()))
            .unwrap_or_default();
        line.bus = Some(BusReport {
            contributors: contributors.iter().map(|c| c.to_string()).collect(),
            actors,
            counters: self.gate.counters().by_name(),
            actors_live: self.gate.actors().values().filter(|a| !a.lost).count(),
            spares,
            slot_takeovers,
        });
        let line = line.to_json();
        let path = || format!("writing {}", self.dir.join("metrics.jsonl").display());
        writeln!(self.metrics, "{line}").with_context(path)?;
        self.metrics.flush().with_context(path)?;
        self.publish_metrics(&line)?;
        Ok(())
    }

    fn publish_metrics(&self, line: &serde_json::Value) -> anyhow::Result<()> {
        let mut flat = BTreeMap::new();
        scalars("", line, &mut flat);
        let msg = Metrics {
            header: Some(self.header.clone()),
            source: "learner".into(),
            iteration: self.trainer.iteration(),
            env_steps: self.trainer.env_steps(),
            scalars: flat.into_iter().collect(),
            json: line.to_string(),
        };
        self.bus.put(&self.keys.metrics("learner"), msg.encode_to_vec())?;
        Ok(())
    }

    fn checkpoint(&mut self) -> anyhow::Result<()> {
        // The counters are run totals: saved with the state they count up to, so that a
        // restarted learner goes on from them.
        let extra = json!({
            "randomization_scale": self.randomization_scale,
            "bus_counters": self.gate.counters().by_name(),
        });
        let stem = self.trainer.save(&self.dir.join("ckpt"), extra)?;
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
    #[test]
    fn the_log_budget_allows_a_bounded_number_of_lines_per_window() {
        let t0 = std::time::Instant::now();
        let mut b = super::LogBudget::new(t0);
        let allowed = (0..1000).filter(|_| b.allow(t0)).count();
        assert_eq!(allowed, super::LogBudget::PER_WINDOW as usize);
        assert_eq!(b.suppressed, 1000 - allowed as u64);
        assert!(b.allow(t0 + super::LogBudget::WINDOW), "a new window");
        assert_eq!(b.suppressed, 0);
    }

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
