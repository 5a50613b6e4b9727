//! The actor service (`dynamite actor`): fetches the run's configuration and the latest weights from the learner,
//! steps its batch of envs with them, publishes trajectory chunks and heartbeats, and follows
//! new weights without restarting. In synchronous mode it collects one chunk per weights
//! version (and round); in asynchronous mode it keeps collecting with the newest it has.
//!
//! Its env columns are the learner's to give: it joins with a random token (`join/<token>`),
//! asking for `--index` if given, and acts as the slot it is given (`a<index>`, the columns and
//! seeds of that slot). With every slot held by a live actor it is a spare: it asks again every
//! few seconds and takes over the first slot whose holder falls silent. It joins again when the
//! learner restarts, and stops if its slot was given to another process.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use bus::{Bus, Shutdown, announce_ready, get_until};
use policy::{ActorCritic, ObsNormalizer};
use prost::Message;
use proto::counter::{Counter, Counters};
use proto::validate::{Expect, decode_for_run, decode_spec, decode_weights};
use proto::{Header, Heartbeat, JoinReply, JoinRequest, RunControl, Weights};

use proto::keys::Keys;
use spec::RunConfig;

use crate::Collector;
use crate::chunk::{ChunkOrigin, to_chunk};

/// Who an actor is and how it starts (its configuration comes from the learner).
#[derive(Debug, Clone)]
pub struct ActorRun {
    /// The run id.
    pub run: String,
    /// The slot to ask the learner for (its id `a<index>`, its env columns and their seeds);
    /// `None`: any free one.
    pub index: Option<usize>,
    /// Simulation threads (default: the run's `train.sim_threads`).
    pub sim_threads: Option<usize>,
    /// How long to wait for the learner's configuration and weights.
    pub wait: Duration,
}

/// The weights an actor acts with.
struct Policy {
    model: ActorCritic,
    normalizer: ObsNormalizer,
    version: u64,
    /// (learner epoch, version, round): a change means "collect again".
    identity: (u64, u64, u32),
    /// When the learner published it (Unix ns).
    sent_unix_ns: u64,
    /// The randomization curriculum's scale to collect with.
    randomization_scale: f32,
    /// Whether to collect with the task's late push regime.
    late_pushes: bool,
}

fn policy_from(w: &Weights, sim_preset: &str) -> anyhow::Result<Policy> {
    let received = rollout::policy_from_weights(w, &crate::obs_layout(), sim_preset)?;
    Ok(Policy {
        model: received.model,
        normalizer: received.meta.normalizer,
        version: w.version,
        identity: (w.learner_epoch, w.version, w.round),
        sent_unix_ns: w.sent_unix_ns,
        randomization_scale: w.randomization_scale,
        late_pushes: w.late_pushes,
    })
}

/// How often an actor asks the learner whether it still holds its slot.
const SLOT_CHECK: Duration = Duration::from_secs(10);

/// A random token for this actor process: the standard library's hasher keys, which are drawn
/// from the operating system's randomness for each process.
fn instance_token() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// Whether the learner announced the run's end (invalid control messages are counted).
fn finished(control: &bus::Subscription, expect: &Expect, counters: &mut Counters) -> bool {
    while let Some(m) = control.try_recv() {
        match decode_for_run::<RunControl>(&m.bytes, expect) {
            Ok(c) if c.kind == proto::run_control::Kind::Finished as i32 => return true,
            Ok(_) => {}
            Err(e) => {
                counters.add(Counter::rejected(&e), 1);
                tracing::warn!("rejected control message: {e}");
            }
        }
    }
    false
}

/// An actor process asking the learner for env columns (cloned into the heartbeat thread,
/// which asks whether the slot is still this process's).
#[derive(Clone)]
struct Joining {
    bus: Arc<Bus>,
    keys: Keys,
    header: Header,
    expect: Expect,
    instance: u64,
    wait: Duration,
    shutdown: Shutdown,
}

/// The wait between two joins of a spare.
const SPARE_RETRY: Duration = Duration::from_secs(2);

impl Joining {
    /// One join query, asking for slot `wanted`; `None` if the learner did not answer.
    fn ask(&self, wanted: Option<usize>) -> anyhow::Result<Option<JoinReply>> {
        let request = JoinRequest {
            header: Some(self.header.clone()),
            instance: self.instance,
            wanted_index: wanted.map_or(-1, |k| k as i64),
        };
        let key = self.keys.join(self.instance);
        let Some(bytes) = self
            .bus
            .request(&key, request.encode_to_vec(), Duration::from_secs(2))?
        else {
            return Ok(None);
        };
        match decode_for_run::<JoinReply>(&bytes, &self.expect) {
            Ok(r) => Ok(Some(r)),
            Err(e) => {
                tracing::warn!("rejected join reply: {e}");
                Ok(None)
            }
        }
    }

    /// Joins until a slot is given (a spare asks every `SPARE_RETRY`); `None` if the run
    /// finished or a stop was asked for first; an error if the learner is silent for `wait`.
    fn join(
        &self,
        wanted: Option<usize>,
        control: &bus::Subscription,
        counters: &mut Counters,
    ) -> anyhow::Result<Option<JoinReply>> {
        let mut heard = Instant::now();
        let mut said_spare = false;
        while !self.shutdown.requested() && !finished(control, &self.expect, counters) {
            match self.ask(wanted)? {
                Some(r) if r.admitted => return Ok(Some(r)),
                Some(r) => {
                    heard = Instant::now();
                    if !said_spare {
                        said_spare = true;
                        println!("spare actor: {}", r.refusal);
                    }
                }
                None if heard.elapsed() > self.wait => anyhow::bail!(
                    "no learner answered the join request for {:.0} s (`--wait-s`)",
                    self.wait.as_secs_f64()
                ),
                None => {}
            }
            std::thread::sleep(SPARE_RETRY);
        }
        Ok(None)
    }
}

/// What to do with weights that differ from the policy's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    /// Newer, from the learner epoch the policy came from.
    Adopt,
    /// Not newer within that epoch.
    Refuse,
    /// Another epoch (a restarted learner, or a forgery): ask the learner.
    Confirm,
}

/// Judges weights of identity `(epoch, version, round)` against the policy's `current` one.
fn judge(current: (u64, u64, u32), w: &Weights) -> Verdict {
    let (epoch, version, round) = current;
    if w.learner_epoch != epoch {
        Verdict::Confirm
    } else if (w.version, w.round) > (version, round) {
        Verdict::Adopt
    } else {
        Verdict::Refuse
    }
}

/// The weights to act with next, if `w` may replace the policy of identity `current`: newer
/// weights of the same learner epoch are taken; weights of another epoch only when the
/// latest-weights query, which only the learner answers (the secure bus's rules), returns that
/// epoch too, and then its answer is taken. Everything else is refused and counted.
fn accept_weights(
    bus: &Bus,
    keys: &Keys,
    expect: &Expect,
    current: (u64, u64, u32),
    w: Weights,
    counters: &mut Counters,
) -> anyhow::Result<Option<Weights>> {
    let refuse = |counters: &mut Counters, why: &str| {
        counters.add(Counter::WeightsRefused, 1);
        let n = counters.get(Counter::WeightsRefused);
        // The first refusal, then one line per hundred: a flood must not flood the log.
        if n == 1 || n.is_multiple_of(100) {
            tracing::warn!(
                "refused weights v{} (epoch {:016x}): {why} ({n} refused so far)",
                w.version,
                w.learner_epoch
            );
        }
    };
    match judge(current, &w) {
        Verdict::Adopt => Ok(Some(w)),
        Verdict::Refuse => {
            refuse(counters, "not newer than the policy");
            Ok(None)
        }
        Verdict::Confirm => {
            let answer = bus.get(&keys.weights_latest(), Duration::from_secs(2))?;
            match answer.map(|b| decode_weights(&b, expect)) {
                Some(Ok(latest)) if latest.learner_epoch == w.learner_epoch => Ok(Some(latest)),
                _ => {
                    refuse(counters, "an epoch the learner does not confirm");
                    Ok(None)
                }
            }
        }
    }
}

/// Shared with the heartbeat thread.
#[derive(Debug, Default)]
struct Status {
    version: AtomicU64,
    newest_seen: AtomicU64,
    chunks_sent: AtomicU64,
    /// The policy version of the last chunk sent, plus one (0: none sent yet).
    last_chunk_version_plus_1: AtomicU64,
    steps_per_s_milli: AtomicU64,
    weights_latency_us: AtomicU64,
    /// Set by the heartbeat thread when the learner says the slot is another process's.
    slot_lost: std::sync::atomic::AtomicBool,
}

/// Runs the actor until the learner finishes the run or it is stopped.
pub fn run(bus: Bus, keys: Keys, args: &ActorRun, shutdown: &Shutdown) -> anyhow::Result<()> {
    let bus = Arc::new(bus);
    let wait = args.wait;
    let spec_bytes =
        get_until(&bus, &keys.spec(), wait, shutdown)?.context("no learner answered with the run's configuration")?;
    let spec = decode_spec(&spec_bytes, &args.run, &proto::Limits::default())?;
    let cfg = RunConfig::from_toml(&spec.config_toml).context("the learner's configuration")?;
    let header = spec.header.clone().context("spec without header")?;
    if cfg.config_hash()? != header.config_hash {
        anyhow::bail!("the learner's configuration does not match its hash");
    }
    let expect = Expect {
        run_id: args.run.clone(),
        config_hash: header.config_hash,
        limits: cfg.limits(),
    };
    let control_sub = bus.subscribe(&keys.control(), 16)?;
    let mut counters = Counters::default();
    let instance = instance_token();
    let joining = Joining {
        bus: bus.clone(),
        keys: keys.clone(),
        header: header.clone(),
        expect: expect.clone(),
        instance,
        wait,
        shutdown: shutdown.clone(),
    };
    let Some(slot) = joining.join(args.index, &control_sub, &mut counters)? else {
        println!("finished actor (never given env columns)");
        return Ok(());
    };
    let index = slot.index as usize;
    let (n_envs, env_offset) = (slot.n_envs as usize, slot.env_offset as usize);
    let actor_id = format!("a{index}");
    let threads = args.sim_threads.unwrap_or(cfg.train.sim_threads);
    let mut collector = Collector::new(
        cfg.sim.clone(),
        &cfg.model,
        n_envs,
        cfg.ppo.rollout_len,
        cfg.train.seed,
        env_offset,
        threads,
    )?;
    let weights_sub = bus.subscribe(&keys.weights(), 64)?;
    let latest = get_until(&bus, &keys.weights_latest(), wait, shutdown)?.context("no weights from the learner")?;
    let mut policy = policy_from(&decode_weights(&latest, &expect)?, &spec.sim_preset)?;
    let status = Arc::new(Status::default());
    status.version.store(policy.version, Ordering::SeqCst);
    status.newest_seen.store(policy.version, Ordering::SeqCst);
    let who = Heartbeat {
        header: Some(header.clone()),
        actor_id: actor_id.clone(),
        n_envs: n_envs as u32,
        pid: std::process::id(),
        instance,
        ..Default::default()
    };
    let still_holds = {
        let joining = joining.clone();
        move || match joining.ask(Some(index)) {
            Ok(Some(r)) => r.admitted && r.index as usize == index,
            // No answer: the learner's silence is the main loop's to judge.
            _ => true,
        }
    };
    let heartbeat = spawn_heartbeat(
        bus.clone(),
        keys.heartbeat(&actor_id),
        who,
        status.clone(),
        Duration::from_secs_f64(cfg.dist.heartbeat_s),
        still_holds,
    );
    announce_ready("actor", &format!("{actor_id} envs {n_envs} offset {env_offset}"));
    let sync = cfg.dist.max_policy_lag == 0;
    let mut last_collected: Option<(u64, u64, u32)> = None;
    let mut seq = 0u64;
    let mut last_query = Instant::now();
    let mut waited: Option<Vec<u8>> = None;
    // When the learner was last heard from (weights, or an answer to the latest-weights query):
    // an actor whose learner has been silent for `wait` stops, saying so, rather than waiting
    // for ever (a restarted learner within that time is followed).
    let mut learner_heard = Instant::now();
    let mut last_status = Instant::now();
    while !shutdown.requested() {
        if finished(&control_sub, &expect, &mut counters) {
            break;
        }
        if status.slot_lost.load(Ordering::SeqCst) {
            // A slot whose holder looked silent may have gone to a spare: stop rather than
            // send chunks the learner drops.
            heartbeat.stop();
            anyhow::bail!("actor {actor_id} lost its env columns to another process: it stops after {seq} chunks");
        }
        // Follow the newest weights on the bus (and the one a wait below may have received).
        let mut received: Vec<Vec<u8>> = waited.take().into_iter().collect();
        while let Some(m) = weights_sub.try_recv() {
            received.push(m.bytes);
        }
        if received.is_empty()
            && sync
            && last_collected == Some(policy.identity)
            && last_query.elapsed() > Duration::from_secs(5)
        {
            // A broadcast may have been lost (router restart): ask for the latest.
            last_query = Instant::now();
            received.extend(bus.get(&keys.weights_latest(), Duration::from_secs(2))?);
        }
        if !received.is_empty() {
            learner_heard = Instant::now();
        }
        let silent = learner_heard.elapsed();
        if silent > wait {
            heartbeat.stop();
            anyhow::bail!(
                "the learner has been silent for {:.0} s (no weights, no answer to the latest-weights query; \
                 `--wait-s` {:.0}): actor {actor_id} stops after {seq} chunks",
                silent.as_secs_f64(),
                wait.as_secs_f64()
            );
        }
        if silent > Duration::from_secs(10) && last_status.elapsed() > Duration::from_secs(10) {
            last_status = Instant::now();
            tracing::warn!(
                "no word from the learner for {:.0} s (waiting for weights after v{}; stopping at {:.0} s)",
                silent.as_secs_f64(),
                policy.version,
                wait.as_secs_f64()
            );
        }
        let mut newest: Option<Weights> = None;
        for bytes in received {
            match decode_weights(&bytes, &expect) {
                Ok(w) => newest = Some(w),
                Err(e) => {
                    counters.add(Counter::rejected(&e), 1);
                    tracing::warn!("rejected weights: {e}");
                }
            }
        }
        let newest = match newest {
            Some(w) if (w.learner_epoch, w.version, w.round) != policy.identity => {
                accept_weights(&bus, &keys, &expect, policy.identity, w, &mut counters)?
            }
            _ => None,
        };
        if let Some(w) = newest {
            status.newest_seen.store(w.version, Ordering::SeqCst);
            match policy_from(&w, &spec.sim_preset) {
                Ok(p) if p.identity.0 != policy.identity.0 => {
                    // A restarted learner: it knows no slots yet, so join again for the same one.
                    match joining.join(Some(index), &control_sub, &mut counters)? {
                        Some(r) if r.index as usize == index => policy = p,
                        Some(r) => {
                            heartbeat.stop();
                            anyhow::bail!(
                                "the restarted learner gave actor {actor_id} slot {} instead of its own: it stops (started again, it joins afresh)",
                                r.index
                            );
                        }
                        None => break,
                    }
                }
                Ok(p) => policy = p,
                Err(e) => {
                    counters.add(Counter::RejectedWeights, 1);
                    tracing::warn!("weights version {} unusable: {e:#}", w.version);
                }
            }
            status.version.store(policy.version, Ordering::SeqCst);
        }
        if sync && last_collected == Some(policy.identity) {
            // Synchronous PPO: this version's chunk is sent; wait for the next weights.
            waited = weights_sub.recv_timeout(Duration::from_millis(50)).map(|m| m.bytes);
            continue;
        }
        if last_collected.map(|(e, v, _)| (e, v)) != Some((policy.identity.0, policy.identity.1)) {
            // First use of these weights: publication-to-acting latency.
            let latency_ns = rollout::unix_ns().saturating_sub(policy.sent_unix_ns);
            status.weights_latency_us.store(latency_ns / 1000, Ordering::SeqCst);
        }
        let t0 = Instant::now();
        collector.set_randomization_scale(policy.randomization_scale);
        collector.set_late_pushes(policy.late_pushes);
        let rollout = collector.collect(&policy.model, &policy.normalizer)?;
        let origin = ChunkOrigin {
            header: &header,
            actor_id: &actor_id,
            seq,
            policy_version: policy.version,
            env_offset,
            diverged_total: collector.n_diverged(),
        };
        let history_len = if cfg.model.uses_history() {
            cfg.model.history_len
        } else {
            0
        };
        let mut chunk = to_chunk(&rollout, &origin, history_len);
        chunk.instance = instance;
        bus.put(&keys.traj(&actor_id), chunk.encode_to_vec())?;
        seq += 1;
        last_collected = Some(policy.identity);
        let rate = (rollout.storage.t * rollout.storage.n) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        status.steps_per_s_milli.store((rate * 1000.0) as u64, Ordering::SeqCst);
        status
            .last_chunk_version_plus_1
            .store(policy.version + 1, Ordering::SeqCst);
        status.chunks_sent.store(seq, Ordering::SeqCst);
    }
    heartbeat.stop();
    println!("finished actor {actor_id} chunks {seq}");
    Ok(())
}

/// The heartbeat thread; stops when dropped or asked.
struct HeartbeatThread {
    stop: Arc<Mutex<bool>>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl HeartbeatThread {
    fn stop(mut self) {
        if let Ok(mut s) = self.stop.lock() {
            *s = true;
        }
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Publishes heartbeats on `key` every `period`: `who`'s fixed fields (header, id, token, envs,
/// pid) with the current status. Every `SLOT_CHECK` it also asks `still_holds` whether the
/// learner still gives this process its slot (off the collection path: an answer that is slow to
/// come delays a heartbeat, not a chunk).
fn spawn_heartbeat(
    bus: Arc<bus::Bus>,
    key: String,
    who: Heartbeat,
    status: Arc<Status>,
    period: Duration,
    mut still_holds: impl FnMut() -> bool + Send + 'static,
) -> HeartbeatThread {
    let stop = Arc::new(Mutex::new(false));
    let stop2 = stop.clone();
    let handle = std::thread::spawn(move || {
        let mut slot_checked = Instant::now();
        loop {
            if stop2.lock().map(|s| *s).unwrap_or(true) {
                break;
            }
            if slot_checked.elapsed() > SLOT_CHECK {
                slot_checked = Instant::now();
                if !still_holds() {
                    status.slot_lost.store(true, Ordering::SeqCst);
                }
            }
            let version = status.version.load(Ordering::SeqCst);
            let hb = Heartbeat {
                env_steps_per_s: status.steps_per_s_milli.load(Ordering::SeqCst) as f64 / 1000.0,
                policy_version: version,
                lag: status.newest_seen.load(Ordering::SeqCst).saturating_sub(version),
                chunks_sent: status.chunks_sent.load(Ordering::SeqCst),
                last_chunk_version: status.last_chunk_version_plus_1.load(Ordering::SeqCst).checked_sub(1),
                weights_latency_ms: status.weights_latency_us.load(Ordering::SeqCst) as f64 / 1000.0,
                ..who.clone()
            };
            if let Err(e) = bus.put(&key, hb.encode_to_vec()) {
                tracing::warn!("heartbeat: {e}");
            }
            std::thread::sleep(period);
        }
    });
    HeartbeatThread {
        stop,
        handle: Some(handle),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn within_an_epoch_only_newer_weights_are_taken_and_another_epoch_is_confirmed_first() {
        let w = |epoch, version, round| Weights {
            learner_epoch: epoch,
            version,
            round,
            ..Default::default()
        };
        let current = (7, 10, 0);
        assert_eq!(judge(current, &w(7, 11, 0)), Verdict::Adopt);
        assert_eq!(judge(current, &w(7, 10, 1)), Verdict::Adopt, "a re-send round");
        assert_eq!(judge(current, &w(7, 9, 5)), Verdict::Refuse, "older");
        assert_eq!(judge(current, &w(7, 10, 0)), Verdict::Refuse, "the same");
        assert_eq!(
            judge(current, &w(8, 1, 0)),
            Verdict::Confirm,
            "a restarted learner, even at an old version"
        );
        assert_eq!(judge(current, &w(8, 1_000_000, 0)), Verdict::Confirm, "or a forgery");
    }

    /// The weights contract: what an actor rebuilds from a `Weights` message acts exactly like
    /// the learner's model, with the learner's normalizer for that version.
    #[test]
    fn an_actor_acts_exactly_like_the_learner_from_a_weights_message() -> anyhow::Result<()> {
        for kind in [
            policy::ModelKind::Mlp,
            policy::ModelKind::Dynamite,
            policy::ModelKind::Lstm,
        ] {
            let cfg = policy::PolicyConfig {
                kind,
                ..policy::PolicyConfig::default()
            };
            let model = ActorCritic::new(&cfg, 11, &Device::Cpu)?;
            let mut normalizer = ObsNormalizer::new(sim::OBS_DIM);
            let batch: Vec<f32> = (0..64 * sim::OBS_DIM)
                .map(|i| ((i * 37) % 101) as f32 / 17.0 - 3.0)
                .collect();
            normalizer.update(&batch);
            let header = Header::new("r", 5);
            let collect = rollout::CollectWith {
                randomization_scale: 0.75,
                late_pushes: true,
            };
            let w = rollout::weights_message(&model, &normalizer, 42, &header, (7, 1), collect)?;
            let expect = Expect {
                run_id: "r".into(),
                config_hash: 5,
                limits: proto::Limits::default(),
            };
            let w = decode_weights(&w.encode_to_vec(), &expect)?;
            let p = policy_from(&w, "flat/train/isaaclab")?;
            assert_eq!((p.version, p.identity), (42, (7, 42, 1)));
            // How the learner asked for this version's rollouts to be collected.
            assert_eq!((p.randomization_scale, p.late_pushes), (0.75, true));
            assert_eq!(p.normalizer.count, normalizer.count);
            assert_eq!(p.normalizer.mean, normalizer.mean);
            assert_eq!(p.normalizer.variance(), normalizer.variance());
            let input = crate::obs_input(&batch[..8 * sim::OBS_DIM], &normalizer)?;
            let input = match (kind, input) {
                (policy::ModelKind::Mlp, i) => i,
                (_, policy::PolicyInput::Obs(o)) => {
                    // History and recurrent models: a one-token window / one step from zero state.
                    if kind == policy::ModelKind::Lstm {
                        policy::PolicyInput::Sequence {
                            obs: o.unsqueeze(1)?,
                            prev_act: candle_core::Tensor::zeros(
                                (8, 1, sim::ACT_DIM),
                                candle_core::DType::F32,
                                &Device::Cpu,
                            )?,
                            first: candle_core::Tensor::ones((8, 1), candle_core::DType::F32, &Device::Cpu)?,
                            h0: candle_core::Tensor::zeros((8, cfg.d_model), candle_core::DType::F32, &Device::Cpu)?,
                            c0: candle_core::Tensor::zeros((8, cfg.d_model), candle_core::DType::F32, &Device::Cpu)?,
                        }
                    } else {
                        let l = cfg.history_len;
                        let pad = candle_core::Tensor::zeros(
                            (8, l - 1, sim::OBS_DIM),
                            candle_core::DType::F32,
                            &Device::Cpu,
                        )?;
                        let mut mask = vec![0f32; 8 * l];
                        for r in 0..8 {
                            mask[r * l + l - 1] = 1.0;
                        }
                        policy::PolicyInput::History {
                            obs: candle_core::Tensor::cat(&[pad, o.unsqueeze(1)?], 1)?,
                            prev_act: candle_core::Tensor::zeros(
                                (8, l, sim::ACT_DIM),
                                candle_core::DType::F32,
                                &Device::Cpu,
                            )?,
                            mask: candle_core::Tensor::from_vec(mask, (8, l), &Device::Cpu)?,
                        }
                    }
                }
                (_, other) => other,
            };
            let a: Vec<f32> = model.forward_input(&input)?.mean.flatten_all()?.to_vec1()?;
            let b: Vec<f32> = p.model.forward_input(&input)?.mean.flatten_all()?.to_vec1()?;
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{kind:?} actions differ"
            );
        }
        Ok(())
    }
}
