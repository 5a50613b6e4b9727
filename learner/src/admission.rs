//! Which chunks make up an iteration: the learner's admission rules as a pure state machine.
//!
//! The service turns bus traffic into [`Event`]s and feeds them to an [`IterationGate`] with the
//! time they happened; the gate answers with a [`Step`]: wait, re-send the weights, or go ahead
//! with the batch. Nothing here reads a clock or a socket, so every rule is tested on made-up
//! chunks and instants (`tests` below); the process tests (`tests/distributed.rs`) check the
//! same rules end to end.
//!
//! The rules, in the order they are applied:
//! - A chunk claiming a version the learner has not reached is refused (`rejected_future_version`).
//! - Per actor, a gap in sequence numbers counts the missing chunks (`chunks_lost`); a number
//!   at or below the last one means the actor restarted (`actor_restarts`).
//! - A chunk more than `max_policy_lag` versions old is stale (`chunks_stale`).
//! - A chunk for env columns the iteration already holds is surplus (`chunks_surplus`) in
//!   synchronous mode, or carried to the next iteration (`chunks_carried`) when lag is allowed;
//!   carried chunks still stale then are dropped.
//! - The batch is ready when it holds `target_envs` columns; or, when some actor is lost (no
//!   heartbeat or chunk within `actor_timeout`) and every live actor has contributed
//!   (`iterations_short`); or after `iteration_timeout` with at least one chunk
//!   (`iterations_timed_out`).
//! - While it waits, the weights are re-sent every `resend_after` (`weights_resent`); and, in
//!   synchronous mode, once per iteration as soon as a live actor's heartbeats have said for
//!   `missing_chunk_grace` that it sent this version's chunk and the chunk has not come: a
//!   chunk lost on the way then costs a collection, not `resend_after` (the actor collects
//!   again on re-sent weights; with lag allowed it sends its next chunk anyway).
//! - The learner knows at most `max_actors` actors: a newcomer to a full table takes the place
//!   of the actor lost longest ago (`actors_evicted`), or is refused with its chunks
//!   (`actors_refused`) while every known actor is live, so that a flood of made-up ids cannot
//!   grow the learner's state or its metrics.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use proto::counter::{Counter, Counters};
use proto::{Heartbeat, TrajectoryChunk};

/// The admission parameters (from the run's `dist` and `ppo` sections).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdmissionRules {
    /// Env columns per iteration (`ppo.n_envs`).
    pub target_envs: usize,
    /// Versions a chunk may lag the learner (`dist.max_policy_lag`; 0 = synchronous).
    pub max_policy_lag: u64,
    /// Silence after which an actor is lost (`dist.heartbeat_s × dist.missed_heartbeats`).
    pub actor_timeout: Duration,
    /// Wait after which an iteration goes ahead with what arrived (`dist.iteration_timeout_s`).
    pub iteration_timeout: Duration,
    /// Wait between re-sends of the weights (`dist.resend_after_s`).
    pub resend_after: Duration,
    /// How long heartbeats must say an actor sent a chunk that never came before the weights
    /// are re-sent for it (two heartbeat periods: a heartbeat may overtake its chunk).
    pub missing_chunk_grace: Duration,
    /// The most actors the learner keeps track of (twice the actors the batch needs).
    pub max_actors: usize,
}

/// What the learner knows of one actor.
#[derive(Debug, Clone)]
pub struct ActorRecord {
    /// When a heartbeat or chunk of it last arrived.
    pub last_heard: Instant,
    /// Its latest heartbeat (default until one arrives).
    pub heartbeat: Heartbeat,
    /// Whether a heartbeat of it has arrived: its join is counted with the first one, which
    /// may come after its first chunks.
    pub joined: bool,
    /// The sequence number of its latest chunk.
    pub last_seq: Option<u64>,
    /// Since when its heartbeats say it sent a chunk of the current version that has not
    /// arrived (`None`: nothing owed).
    pub chunk_missing_since: Option<Instant>,
    /// Whether it is dropped from iterations until heard from again.
    pub lost: bool,
}

impl ActorRecord {
    fn heard(now: Instant) -> Self {
        Self {
            last_heard: now,
            heartbeat: Heartbeat::default(),
            joined: false,
            last_seq: None,
            chunk_missing_since: None,
            lost: false,
        }
    }
}

/// An input to the gate. Messages arrive validated and attributed (the key matches the actor
/// id): decoding and the key check are the service's.
#[derive(Debug, Clone)]
pub enum Event {
    /// A trajectory chunk (boxed: a chunk is ~1 kB of header before its arrays).
    Chunk(Box<TrajectoryChunk>),
    /// An actor's heartbeat.
    Heartbeat(Heartbeat),
    /// Time passed (liveness and timers are checked).
    Tick,
    /// The service is asked to stop.
    Stop,
}

/// What a chunk offered to the gate became.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admission {
    /// Part of this iteration's batch.
    Pending,
    /// Kept for the next iteration.
    Carried,
    /// Dropped: its columns are already in the batch.
    Surplus,
    /// Dropped: older than the allowed lag.
    Stale,
    /// Dropped: a version the learner has not reached.
    FutureVersion,
    /// Dropped: from an actor the full table has no place for.
    Refused,
}

/// Why a batch is ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Completion {
    /// Every column arrived.
    Full,
    /// An actor is lost and every live one contributed.
    Short,
    /// The iteration timed out with some columns.
    TimedOut,
}

/// The gate's answer to an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Keep waiting.
    Wait,
    /// Publish the weights again, as re-send `round`.
    Resend {
        /// Re-send number within the iteration (1, 2, ...).
        round: u32,
    },
    /// The batch is ready: take it with [`IterationGate::take_batch`].
    Ready(Completion),
    /// Stopped before the batch was ready.
    Stopped,
}

/// One learner's admission state across iterations.
#[derive(Debug)]
pub struct IterationGate {
    rules: AdmissionRules,
    version: u64,
    started: Instant,
    /// Re-sends of this iteration's weights by the timer (`resend_after`).
    timed_resends: u32,
    /// Whether this iteration's weights were already re-sent for a missing chunk.
    resent_for_missing_chunk: bool,
    actors: BTreeMap<String, ActorRecord>,
    pending: Vec<TrajectoryChunk>,
    carried: Vec<TrajectoryChunk>,
    counters: Counters,
    /// Actors marked lost since the service last asked (for its log).
    newly_lost: Vec<String>,
}

impl IterationGate {
    /// A gate that has heard from no actor yet.
    pub fn new(rules: AdmissionRules, now: Instant) -> Self {
        Self {
            rules,
            version: 0,
            started: now,
            timed_resends: 0,
            resent_for_missing_chunk: false,
            actors: BTreeMap::new(),
            pending: Vec::new(),
            carried: Vec::new(),
            counters: Counters::default(),
            newly_lost: Vec::new(),
        }
    }

    /// Starts gathering the iteration that updates policy `version` (the weights of `version`
    /// are being published): chunks carried from the last one are offered first.
    pub fn begin(&mut self, version: u64, now: Instant) {
        self.version = version;
        self.started = now;
        self.timed_resends = 0;
        self.resent_for_missing_chunk = false;
        for a in self.actors.values_mut() {
            a.chunk_missing_since = None;
        }
        self.pending.clear();
        let lag = self.rules.max_policy_lag;
        self.pending = std::mem::take(&mut self.carried)
            .into_iter()
            .filter(|c| version.saturating_sub(c.policy_version) <= lag)
            .collect();
    }

    /// Feeds one event that happened at `now`.
    pub fn on(&mut self, event: Event, now: Instant) -> Step {
        match event {
            Event::Chunk(c) => {
                self.offer(*c, now);
            }
            Event::Heartbeat(hb) => self.heartbeat(hb, now),
            Event::Tick => self.mark_lost(now),
            Event::Stop => return Step::Stopped,
        }
        self.decide(now)
    }

    /// Offers a chunk; returns what became of it.
    pub fn offer(&mut self, c: TrajectoryChunk, now: Instant) -> Admission {
        if c.policy_version > self.version {
            self.counters.add(Counter::RejectedFutureVersion, 1);
            return Admission::FutureVersion;
        }
        if !self.make_room_for(&c.actor_id) {
            return Admission::Refused;
        }
        let a = self
            .actors
            .entry(c.actor_id.clone())
            .or_insert_with(|| ActorRecord::heard(now));
        a.last_heard = now;
        a.chunk_missing_since = None;
        match a.last_seq {
            Some(last) if c.seq > last + 1 => self.counters.add(Counter::ChunksLost, c.seq - last - 1),
            Some(last) if c.seq <= last => self.counters.add(Counter::ActorRestarts, 1),
            _ => {}
        }
        a.last_seq = Some(c.seq);
        if self.version - c.policy_version > self.rules.max_policy_lag {
            self.counters.add(Counter::ChunksStale, 1);
            return Admission::Stale;
        }
        let columns_taken = self
            .pending
            .iter()
            .any(|p| p.env_offset < c.env_offset + c.n_envs && c.env_offset < p.env_offset + p.n_envs);
        if !columns_taken {
            self.pending.push(c);
            Admission::Pending
        } else if self.rules.max_policy_lag > 0 {
            self.carried.push(c);
            self.counters.add(Counter::ChunksCarried, 1);
            Admission::Carried
        } else {
            self.counters.add(Counter::ChunksSurplus, 1);
            Admission::Surplus
        }
    }

    /// Records a heartbeat: a new actor joins (also one first heard by its chunks), a lost one
    /// is back.
    pub fn heartbeat(&mut self, hb: Heartbeat, now: Instant) {
        if !self.make_room_for(&hb.actor_id) {
            return;
        }
        let owes = self.owes_a_chunk(&hb);
        let a = self
            .actors
            .entry(hb.actor_id.clone())
            .or_insert_with(|| ActorRecord::heard(now));
        a.chunk_missing_since = if owes {
            a.chunk_missing_since.or(Some(now))
        } else {
            None
        };
        if !a.joined {
            a.joined = true;
            self.counters.add(Counter::ActorsJoined, 1);
        } else if a.lost {
            self.counters.add(Counter::ActorsRejoined, 1);
        }
        a.lost = false;
        a.last_heard = now;
        a.heartbeat = hb;
    }

    /// Whether heartbeat `hb` says its actor sent a chunk of this version that is not here: it
    /// may be on its way (a heartbeat can overtake its chunk) or lost. Only in synchronous mode
    /// (with lag allowed the actor's next chunk comes anyway), and only once a chunk of that
    /// actor came to this learner process (a restarted one cannot compare the counts).
    fn owes_a_chunk(&self, hb: &Heartbeat) -> bool {
        let received = match self.actors.get(&hb.actor_id).and_then(|a| a.last_seq) {
            Some(last) => last + 1,
            None => return false,
        };
        self.rules.max_policy_lag == 0
            && hb.last_chunk_version == Some(self.version)
            && hb.chunks_sent > received
            && !self.pending.iter().any(|c| c.actor_id == hb.actor_id)
    }

    /// Whether actor `id` has (or now gets) a place in the table: a known actor, a free place,
    /// or the place of the actor lost longest ago. Otherwise it is refused and counted.
    fn make_room_for(&mut self, id: &str) -> bool {
        if self.actors.contains_key(id) || self.actors.len() < self.rules.max_actors {
            return true;
        }
        let longest_lost = self
            .actors
            .iter()
            .filter(|(_, a)| a.lost)
            .min_by_key(|(_, a)| a.last_heard)
            .map(|(id, _)| id.clone());
        match longest_lost {
            Some(old) => {
                self.actors.remove(&old);
                self.counters.add(Counter::ActorsEvicted, 1);
                true
            }
            None => {
                self.counters.add(Counter::ActorsRefused, 1);
                false
            }
        }
    }

    /// Marks the actors silent for longer than `actor_timeout` as lost (every `Tick` does).
    pub fn mark_lost(&mut self, now: Instant) {
        for (id, a) in &mut self.actors {
            if !a.lost && now.saturating_duration_since(a.last_heard) > self.rules.actor_timeout {
                a.lost = true;
                self.counters.add(Counter::ActorsLost, 1);
                self.newly_lost.push(id.clone());
            }
        }
    }

    /// The actors marked lost since the last call.
    pub fn take_newly_lost(&mut self) -> Vec<String> {
        std::mem::take(&mut self.newly_lost)
    }

    /// Whether a live actor's heartbeats have said for longer than `missing_chunk_grace` that
    /// it sent a chunk of this version that has not arrived.
    fn a_chunk_is_missing(&self, now: Instant) -> bool {
        self.actors.values().any(|a| {
            !a.lost
                && a.chunk_missing_since
                    .is_some_and(|t| now.saturating_duration_since(t) > self.rules.missing_chunk_grace)
        })
    }

    /// Re-sends of this iteration's weights so far, of either kind: the round of the latest.
    fn resends(&self) -> u32 {
        self.timed_resends + u32::from(self.resent_for_missing_chunk)
    }

    /// Whether the batch is ready, the weights are due again, or neither.
    pub fn decide(&mut self, now: Instant) -> Step {
        if self.pending_envs() >= self.rules.target_envs {
            return Step::Ready(Completion::Full);
        }
        let mut live = self.actors.iter().filter(|(_, a)| !a.lost).map(|(id, _)| id);
        let someone_lost = self.actors.values().any(|a| a.lost);
        let all_live_in =
            self.actors.values().any(|a| !a.lost) && live.all(|id| self.pending.iter().any(|c| &c.actor_id == id));
        if !self.pending.is_empty() && someone_lost && all_live_in {
            self.counters.add(Counter::IterationsShort, 1);
            return Step::Ready(Completion::Short);
        }
        let waited = now.saturating_duration_since(self.started);
        if !self.pending.is_empty() && waited > self.rules.iteration_timeout {
            self.counters.add(Counter::IterationsTimedOut, 1);
            return Step::Ready(Completion::TimedOut);
        }
        if !self.resent_for_missing_chunk && self.a_chunk_is_missing(now) {
            self.resent_for_missing_chunk = true;
            self.counters.add(Counter::WeightsResent, 1);
            return Step::Resend { round: self.resends() };
        }
        if waited > self.rules.resend_after * (self.timed_resends + 1) {
            self.timed_resends += 1;
            self.counters.add(Counter::WeightsResent, 1);
            return Step::Resend { round: self.resends() };
        }
        Step::Wait
    }

    /// The iteration's chunks (the gate is empty until the next [`begin`](Self::begin)).
    pub fn take_batch(&mut self) -> Vec<TrajectoryChunk> {
        std::mem::take(&mut self.pending)
    }

    /// Env columns gathered so far.
    pub fn pending_envs(&self) -> usize {
        self.pending.iter().map(|c| c.n_envs as usize).sum()
    }

    /// The actors heard from, by id.
    pub fn actors(&self) -> &BTreeMap<String, ActorRecord> {
        &self.actors
    }

    /// The admission counters (the service adds its own, e.g. rejected messages).
    pub fn counters_mut(&mut self) -> &mut Counters {
        &mut self.counters
    }

    /// The counters so far.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules(target_envs: usize, max_policy_lag: u64) -> AdmissionRules {
        AdmissionRules {
            target_envs,
            max_policy_lag,
            actor_timeout: Duration::from_secs(3),
            iteration_timeout: Duration::from_secs(60),
            resend_after: Duration::from_secs(10),
            missing_chunk_grace: Duration::from_secs(2),
            max_actors: 4,
        }
    }

    fn chunk(actor: &str, seq: u64, version: u64, env_offset: u32, n_envs: u32) -> TrajectoryChunk {
        TrajectoryChunk {
            actor_id: actor.into(),
            seq,
            policy_version: version,
            env_offset,
            n_envs,
            ..TrajectoryChunk::default()
        }
    }

    fn heartbeat(actor: &str) -> Heartbeat {
        Heartbeat {
            actor_id: actor.into(),
            n_envs: 4,
            ..Heartbeat::default()
        }
    }

    fn secs(t0: Instant, s: f64) -> Instant {
        t0 + Duration::from_secs_f64(s)
    }

    /// A gate at version `v` that has heard both actors `a` and `b`.
    fn gate_with_two_actors(r: AdmissionRules, v: u64, t0: Instant) -> IterationGate {
        let mut g = IterationGate::new(r, t0);
        g.begin(v, t0);
        g.on(Event::Heartbeat(heartbeat("a")), t0);
        g.on(Event::Heartbeat(heartbeat("b")), t0);
        g
    }

    #[test]
    fn the_batch_is_ready_when_every_column_arrived() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(8, 0), 3, t0);
        assert_eq!(g.on(Event::Chunk(Box::new(chunk("a", 0, 3, 0, 4))), t0), Step::Wait);
        assert_eq!(
            g.on(Event::Chunk(Box::new(chunk("b", 0, 3, 4, 4))), t0),
            Step::Ready(Completion::Full)
        );
        let batch = g.take_batch();
        assert_eq!(batch.len(), 2);
        assert_eq!(g.pending_envs(), 0);
        assert_eq!(g.counters().get(Counter::ActorsJoined), 2);
    }

    /// An actor's chunks may reach the learner before its first heartbeat: it joins once, when
    /// the heartbeat comes, and never counts as rejoined.
    #[test]
    fn an_actor_heard_first_by_its_chunk_joins_with_its_first_heartbeat() {
        let t0 = Instant::now();
        let mut g = IterationGate::new(rules(8, 0), t0);
        g.begin(3, t0);
        g.on(Event::Chunk(Box::new(chunk("a", 0, 3, 0, 4))), t0);
        assert_eq!(g.counters().get(Counter::ActorsJoined), 0);
        g.on(Event::Heartbeat(heartbeat("a")), t0);
        g.on(Event::Heartbeat(heartbeat("a")), t0);
        assert_eq!(g.counters().get(Counter::ActorsJoined), 1);
        assert_eq!(g.counters().get(Counter::ActorsRejoined), 0);
    }

    #[test]
    fn a_chunk_from_a_future_version_is_refused() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(8, 0), 3, t0);
        assert_eq!(g.offer(chunk("a", 0, 4, 0, 4), t0), Admission::FutureVersion);
        assert_eq!(g.counters().get(Counter::RejectedFutureVersion), 1);
        assert_eq!(g.pending_envs(), 0);
    }

    #[test]
    fn stale_chunks_are_dropped_and_lag_allows_older_ones() {
        let t0 = Instant::now();
        let mut sync = gate_with_two_actors(rules(8, 0), 3, t0);
        assert_eq!(sync.offer(chunk("a", 0, 2, 0, 4), t0), Admission::Stale);
        assert_eq!(sync.counters().get(Counter::ChunksStale), 1);
        let mut lagged = gate_with_two_actors(rules(8, 1), 3, t0);
        assert_eq!(lagged.offer(chunk("a", 0, 2, 0, 4), t0), Admission::Pending);
        assert_eq!(lagged.offer(chunk("b", 0, 1, 4, 4), t0), Admission::Stale);
    }

    #[test]
    fn columns_already_held_are_surplus_when_synchronous_and_carried_when_lag_is_allowed() {
        let t0 = Instant::now();
        let mut sync = gate_with_two_actors(rules(8, 0), 3, t0);
        sync.offer(chunk("a", 0, 3, 0, 4), t0);
        // Overlapping columns 2..6 with 0..4.
        assert_eq!(sync.offer(chunk("b", 0, 3, 2, 4), t0), Admission::Surplus);
        assert_eq!(sync.counters().get(Counter::ChunksSurplus), 1);

        let mut lagged = gate_with_two_actors(rules(8, 1), 3, t0);
        lagged.offer(chunk("a", 0, 3, 0, 4), t0);
        assert_eq!(lagged.offer(chunk("a", 1, 3, 0, 4), t0), Admission::Carried);
        assert_eq!(lagged.counters().get(Counter::ChunksCarried), 1);
        lagged.take_batch();
        // The carried chunk opens the next iteration (one version later, within the lag)...
        lagged.begin(4, t0);
        assert_eq!(lagged.pending_envs(), 4);
        // ...but not the one after, where it would be two versions old.
        lagged.offer(chunk("a", 2, 4, 0, 4), t0);
        lagged.offer(chunk("a", 3, 4, 0, 4), t0);
        lagged.take_batch();
        lagged.begin(6, t0);
        assert_eq!(lagged.pending_envs(), 0, "a carried chunk that went stale is dropped");
    }

    #[test]
    fn gaps_in_sequence_numbers_count_lost_chunks_and_a_reset_counts_a_restart() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(64, 1), 3, t0);
        g.offer(chunk("a", 0, 3, 0, 4), t0);
        g.offer(chunk("a", 3, 3, 4, 4), t0);
        assert_eq!(g.counters().get(Counter::ChunksLost), 2, "seq 1 and 2 never came");
        g.offer(chunk("a", 0, 3, 8, 4), t0);
        assert_eq!(g.counters().get(Counter::ActorRestarts), 1);
        assert_eq!(g.counters().get(Counter::ChunksLost), 2);
    }

    /// A flood of made-up actor ids fills the table to its bound and no further: the newcomers
    /// and their chunks are refused while every known actor is live; once one is lost, a
    /// newcomer takes its place.
    #[test]
    fn the_actor_table_is_bounded_and_a_lost_actor_makes_room() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(8, 0), 3, t0);
        for i in 0..1000 {
            g.on(Event::Heartbeat(heartbeat(&format!("fake{i}"))), secs(t0, 0.5));
        }
        assert_eq!(g.actors().len(), 4, "the bound of the rules");
        assert_eq!(g.counters().get(Counter::ActorsRefused), 998);
        assert_eq!(g.counters().get(Counter::ActorsJoined), 4);
        assert_eq!(
            g.offer(chunk("intruder", 0, 3, 4, 4), secs(t0, 0.6)),
            Admission::Refused,
            "a chunk from an id without a place is dropped"
        );
        assert_eq!(g.pending_envs(), 0);
        // Everyone but a and the newest fake goes silent and is lost; a newcomer takes the
        // place of the one lost longest ago.
        g.on(Event::Heartbeat(heartbeat("a")), secs(t0, 3.0));
        g.on(Event::Heartbeat(heartbeat("fake1")), secs(t0, 3.0));
        g.on(Event::Tick, secs(t0, 3.7));
        assert!(g.actors()["b"].lost && g.actors()["fake0"].lost);
        g.on(Event::Heartbeat(heartbeat("b2")), secs(t0, 3.8));
        assert!(g.actors().contains_key("b2"), "{:?}", g.actors().keys());
        assert_eq!(g.actors().len(), 4);
        assert_eq!(g.counters().get(Counter::ActorsEvicted), 1);
    }

    #[test]
    fn a_silent_actor_is_lost_and_the_iteration_goes_ahead_with_the_live_ones() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(8, 0), 3, t0);
        assert_eq!(
            g.on(Event::Chunk(Box::new(chunk("a", 0, 3, 0, 4))), secs(t0, 1.0)),
            Step::Wait
        );
        // b is silent; a keeps beating.
        g.on(Event::Heartbeat(heartbeat("a")), secs(t0, 2.5));
        assert_eq!(g.on(Event::Tick, secs(t0, 2.9)), Step::Wait, "3 s have not passed");
        assert_eq!(g.on(Event::Tick, secs(t0, 3.1)), Step::Ready(Completion::Short));
        assert!(g.actors()["b"].lost && !g.actors()["a"].lost);
        assert_eq!(g.take_newly_lost(), vec!["b".to_string()]);
        assert!(g.take_newly_lost().is_empty(), "each loss is reported once");
        assert_eq!(g.counters().get(Counter::ActorsLost), 1);
        assert_eq!(g.counters().get(Counter::IterationsShort), 1);
        // b is back with its heartbeat.
        g.take_batch();
        g.begin(4, secs(t0, 4.0));
        g.on(Event::Heartbeat(heartbeat("b")), secs(t0, 4.0));
        assert!(!g.actors()["b"].lost);
        assert_eq!(g.counters().get(Counter::ActorsRejoined), 1);
    }

    #[test]
    fn a_lost_actor_does_not_end_an_iteration_before_every_live_one_contributed() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(12, 0), 3, t0);
        g.on(Event::Heartbeat(heartbeat("c")), t0);
        g.on(Event::Chunk(Box::new(chunk("a", 0, 3, 0, 4))), secs(t0, 0.5));
        for (id, t) in [("a", 2.0), ("b", 2.0), ("a", 4.0), ("b", 4.0)] {
            g.on(Event::Heartbeat(heartbeat(id)), secs(t0, t));
        }
        assert_eq!(
            g.on(Event::Tick, secs(t0, 4.5)),
            Step::Wait,
            "c lost, but b has not sent"
        );
        assert!(g.actors()["c"].lost);
        assert_eq!(
            g.on(Event::Chunk(Box::new(chunk("b", 0, 3, 4, 4))), secs(t0, 4.6)),
            Step::Ready(Completion::Short)
        );
    }

    /// A heartbeat of actor `id`: it runs `version`, has sent `chunks_sent` chunks, the last one
    /// made with `last_chunk_version`.
    fn heartbeat_after(id: &str, version: u64, chunks_sent: u64, last_chunk_version: Option<u64>) -> Heartbeat {
        Heartbeat {
            policy_version: version,
            chunks_sent,
            last_chunk_version,
            ..heartbeat(id)
        }
    }

    /// A gate at version 3 whose actors `a` and `b` each delivered chunk 0 for version 2.
    fn gate_after_one_iteration(r: AdmissionRules, t0: Instant) -> IterationGate {
        let mut g = gate_with_two_actors(r, 2, t0);
        g.offer(chunk("a", 0, 2, 0, 4), t0);
        g.offer(chunk("b", 0, 2, 4, 4), t0);
        g.take_batch();
        g.begin(3, t0);
        g
    }

    /// In synchronous mode an actor that sent its chunk waits for the next weights: a chunk
    /// lost on the way would hold the iteration until the timed re-send. Its heartbeats say it
    /// was sent, so the weights go out again after the grace, once, without putting off the
    /// timed re-sends, and its new chunk fills the batch.
    #[test]
    fn a_chunk_the_heartbeats_say_was_sent_but_never_came_is_asked_for_again_once() {
        let t0 = Instant::now();
        let mut g = gate_after_one_iteration(rules(8, 0), t0);
        g.on(Event::Chunk(Box::new(chunk("a", 1, 3, 0, 4))), secs(t0, 0.1));
        let b_sent_chunk_1 = || Event::Heartbeat(heartbeat_after("b", 3, 2, Some(3)));
        g.on(b_sent_chunk_1(), secs(t0, 0.5));
        g.on(b_sent_chunk_1(), secs(t0, 1.5));
        assert_eq!(
            g.on(Event::Tick, secs(t0, 2.4)),
            Step::Wait,
            "within the grace it may be on its way"
        );
        assert_eq!(g.on(Event::Tick, secs(t0, 2.6)), Step::Resend { round: 1 });
        g.on(b_sent_chunk_1(), secs(t0, 3.0));
        assert_eq!(
            g.on(Event::Tick, secs(t0, 6.0)),
            Step::Wait,
            "one such re-send per iteration"
        );
        assert_eq!(
            g.on(Event::Tick, secs(t0, 10.5)),
            Step::Resend { round: 2 },
            "the timed re-send keeps its time"
        );
        assert_eq!(
            g.on(Event::Chunk(Box::new(chunk("b", 2, 3, 4, 4))), secs(t0, 11.0)),
            Step::Ready(Completion::Full)
        );
        assert_eq!(g.counters().get(Counter::ChunksLost), 1, "chunk 1 of b");
        assert_eq!(g.counters().get(Counter::WeightsResent), 2);
        // The next iteration may re-send for a missing chunk again.
        g.take_batch();
        g.begin(4, secs(t0, 11.0));
        g.on(Event::Chunk(Box::new(chunk("a", 2, 4, 0, 4))), secs(t0, 11.1));
        g.on(Event::Heartbeat(heartbeat_after("b", 4, 4, Some(4))), secs(t0, 11.5));
        assert_eq!(g.on(Event::Tick, secs(t0, 13.6)), Step::Resend { round: 1 });
    }

    /// Nothing is owed by an actor whose chunk is here, one still collecting (its last chunk, of
    /// older weights, lost on the way), one this learner process has had no chunk from yet (a restarted learner
    /// cannot compare counts), or any actor when lag is allowed (actors do not wait for weights
    /// then): no early re-send.
    #[test]
    fn heartbeats_of_actors_that_owe_no_chunk_of_this_version_do_not_resend() {
        let t0 = Instant::now();
        let mut g = gate_after_one_iteration(rules(12, 0), t0);
        g.on(Event::Heartbeat(heartbeat("c")), t0);
        g.on(Event::Chunk(Box::new(chunk("a", 1, 3, 0, 4))), secs(t0, 0.1));
        for t in [0.5, 1.5, 2.5, 3.5] {
            g.on(Event::Heartbeat(heartbeat_after("a", 3, 2, Some(3))), secs(t0, t));
            g.on(Event::Heartbeat(heartbeat_after("b", 3, 2, Some(2))), secs(t0, t));
            g.on(Event::Heartbeat(heartbeat_after("c", 3, 50, Some(3))), secs(t0, t));
        }
        assert_eq!(g.on(Event::Tick, secs(t0, 4.0)), Step::Wait);
        assert_eq!(g.counters().get(Counter::WeightsResent), 0);

        let mut lagged = gate_after_one_iteration(rules(8, 1), t0);
        lagged.on(Event::Chunk(Box::new(chunk("a", 1, 3, 0, 4))), secs(t0, 0.1));
        for t in [0.5, 1.5, 2.5] {
            lagged.on(Event::Heartbeat(heartbeat_after("b", 3, 2, Some(3))), secs(t0, t));
        }
        assert_eq!(lagged.on(Event::Tick, secs(t0, 3.0)), Step::Wait);
    }

    #[test]
    fn an_iteration_times_out_only_with_some_columns_and_resends_the_weights_while_waiting() {
        let t0 = Instant::now();
        let mut g = IterationGate::new(rules(8, 0), t0);
        g.begin(0, t0);
        assert_eq!(g.on(Event::Tick, secs(t0, 9.0)), Step::Wait);
        assert_eq!(g.on(Event::Tick, secs(t0, 10.5)), Step::Resend { round: 1 });
        assert_eq!(g.on(Event::Tick, secs(t0, 11.0)), Step::Wait);
        assert_eq!(g.on(Event::Tick, secs(t0, 20.5)), Step::Resend { round: 2 });
        assert_eq!(g.counters().get(Counter::WeightsResent), 2);
        // Past the timeout with nothing: keep waiting (and re-sending).
        assert_eq!(g.on(Event::Tick, secs(t0, 61.0)), Step::Resend { round: 3 });
        assert_eq!(
            g.on(Event::Chunk(Box::new(chunk("a", 0, 0, 0, 4))), secs(t0, 61.5)),
            Step::Ready(Completion::TimedOut),
            "the first chunk after the timeout ends the wait"
        );
        assert_eq!(g.counters().get(Counter::IterationsTimedOut), 1);
        assert_eq!(g.take_batch().len(), 1);
    }

    #[test]
    fn stop_ends_the_wait() {
        let t0 = Instant::now();
        let mut g = gate_with_two_actors(rules(8, 0), 0, t0);
        g.on(Event::Chunk(Box::new(chunk("a", 0, 0, 0, 4))), t0);
        assert_eq!(g.on(Event::Stop, t0), Step::Stopped);
    }
}
