//! The services' counters: every message dropped, every actor lost or back, every iteration cut
//! short. One closed set of names, so a metrics reader and a test can only ask for counters that
//! exist; they appear in metrics as `bus.counters.<name>`.

use std::collections::BTreeMap;

use crate::DecodeError;

/// One counter. A new variant needs a name in [`Counter::name`] and a place in `FIXED`, so that
/// run totals saved in a checkpoint read back.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Counter {
    /// A message that failed validation, by reason (`rejected_<kind>`, see [`DecodeError::kind`]).
    Rejected(&'static str),
    /// A chunk claiming a policy version the learner has not reached.
    RejectedFutureVersion,
    /// A weights message an actor could not rebuild a policy from.
    RejectedWeights,
    /// A new actor was heard from.
    ActorsJoined,
    /// An actor marked lost was heard from again.
    ActorsRejoined,
    /// An actor missed its heartbeats and was dropped from the iteration.
    ActorsLost,
    /// Chunks missing from an actor's sequence.
    ChunksLost,
    /// An actor's sequence numbers restarted (a new process).
    ActorRestarts,
    /// A chunk older than the allowed policy lag.
    ChunksStale,
    /// A chunk for columns already filled, kept for the next iteration (asynchronous mode).
    ChunksCarried,
    /// A chunk for columns already filled, dropped (synchronous mode).
    ChunksSurplus,
    /// An iteration that went ahead without a lost actor's columns.
    IterationsShort,
    /// An iteration that went ahead at its timeout with the columns that had arrived.
    IterationsTimedOut,
    /// Weights published again for an iteration still waiting.
    WeightsResent,
    /// The router link was lost.
    BusDisconnects,
    /// The router link came back.
    BusReconnects,
    /// Announced checkpoints the evaluator skipped for a newer one.
    CheckpointsSkipped,
    /// Checkpoints the evaluator could not evaluate.
    CheckpointsFailed,
    /// Times the learner resumed the run from a checkpoint (a restart or a continued run).
    LearnerResumes,
    /// A new actor id the learner's full table had no place for (its messages dropped).
    ActorsRefused,
    /// A lost actor forgotten to make a place for a new one.
    ActorsEvicted,
    /// Weights an actor refused: not newer than its policy within the learner's epoch, or of an
    /// epoch the learner's own latest-weights answer does not confirm.
    WeightsRefused,
    /// A chunk not from the holder of its env columns (another token, other columns, no slot).
    ChunksUnassigned,
    /// A heartbeat not from the holder of its actor id's slot.
    HeartbeatsUnassigned,
    /// A join answered with a refusal: every slot held by a live actor (a spare asks again).
    JoinsRefused,
}

/// The counters with fixed names (every variant but `Rejected`), for reading names back.
const FIXED: [Counter; 24] = [
    Counter::RejectedFutureVersion,
    Counter::RejectedWeights,
    Counter::ActorsJoined,
    Counter::ActorsRejoined,
    Counter::ActorsLost,
    Counter::ChunksLost,
    Counter::ActorRestarts,
    Counter::ChunksStale,
    Counter::ChunksCarried,
    Counter::ChunksSurplus,
    Counter::IterationsShort,
    Counter::IterationsTimedOut,
    Counter::WeightsResent,
    Counter::BusDisconnects,
    Counter::BusReconnects,
    Counter::CheckpointsSkipped,
    Counter::CheckpointsFailed,
    Counter::LearnerResumes,
    Counter::ActorsRefused,
    Counter::ActorsEvicted,
    Counter::WeightsRefused,
    Counter::ChunksUnassigned,
    Counter::HeartbeatsUnassigned,
    Counter::JoinsRefused,
];

impl Counter {
    /// The counter for a message dropped with `err`.
    pub fn rejected(err: &DecodeError) -> Self {
        Self::Rejected(err.kind())
    }

    /// The name in metrics.
    pub fn name(&self) -> String {
        let fixed = match self {
            Self::Rejected(kind) => return format!("rejected_{kind}"),
            Self::RejectedFutureVersion => "rejected_future_version",
            Self::RejectedWeights => "rejected_weights",
            Self::ActorsJoined => "actors_joined",
            Self::ActorsRejoined => "actors_rejoined",
            Self::ActorsLost => "actors_lost",
            Self::ChunksLost => "chunks_lost",
            Self::ActorRestarts => "actor_restarts",
            Self::ChunksStale => "chunks_stale",
            Self::ChunksCarried => "chunks_carried",
            Self::ChunksSurplus => "chunks_surplus",
            Self::IterationsShort => "iterations_short",
            Self::IterationsTimedOut => "iterations_timed_out",
            Self::WeightsResent => "weights_resent",
            Self::BusDisconnects => "bus_disconnects",
            Self::BusReconnects => "bus_reconnects",
            Self::CheckpointsSkipped => "checkpoints_skipped",
            Self::CheckpointsFailed => "checkpoints_failed",
            Self::LearnerResumes => "learner_resumes",
            Self::ActorsRefused => "actors_refused",
            Self::ActorsEvicted => "actors_evicted",
            Self::WeightsRefused => "weights_refused",
            Self::ChunksUnassigned => "chunks_unassigned",
            Self::HeartbeatsUnassigned => "heartbeats_unassigned",
            Self::JoinsRefused => "joins_refused",
        };
        fixed.to_string()
    }

    /// The counter named `name` in metrics ([`name`](Self::name) read back), if there is one.
    pub fn from_name(name: &str) -> Option<Self> {
        if let Some(kind) = name.strip_prefix("rejected_")
            && let Some(kind) = DecodeError::KINDS.iter().find(|k| **k == kind)
        {
            return Some(Self::Rejected(kind));
        }
        FIXED.iter().copied().find(|c| c.name() == name)
    }
}

/// Monotonic counters, reported in metrics by name.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Counters(BTreeMap<Counter, u64>);

impl Counters {
    /// Adds `n` to `counter`.
    pub fn add(&mut self, counter: Counter, n: u64) {
        *self.0.entry(counter).or_default() += n;
    }

    /// The count of `counter` (0 if it never happened).
    pub fn get(&self, counter: Counter) -> u64 {
        self.0.get(&counter).copied().unwrap_or(0)
    }

    /// Name → count, for metrics.
    pub fn by_name(&self) -> BTreeMap<String, u64> {
        self.0.iter().map(|(c, n)| (c.name(), *n)).collect()
    }

    /// Counters read back from [`by_name`](Self::by_name) (e.g. a checkpoint's run totals),
    /// with the names this build does not know, which are left out.
    pub fn from_names(names: &BTreeMap<String, u64>) -> (Self, Vec<String>) {
        let mut counters = Self::default();
        let mut unknown = Vec::new();
        for (name, n) in names {
            match Counter::from_name(name) {
                Some(c) => counters.add(c, *n),
                None => unknown.push(name.clone()),
            }
        }
        (counters, unknown)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_add_up_and_keep_the_metric_names() {
        let mut c = Counters::default();
        c.add(Counter::ChunksStale, 2);
        c.add(Counter::ChunksStale, 1);
        c.add(Counter::Rejected("foreign_run"), 1);
        assert_eq!(c.get(Counter::ChunksStale), 3);
        assert_eq!(c.get(Counter::ChunksLost), 0);
        let names = c.by_name();
        assert_eq!(names["chunks_stale"], 3);
        assert_eq!(names["rejected_foreign_run"], 1);
    }

    /// Run totals survive a restart through their names: every counter reads back as itself,
    /// and a name this build does not know is reported, not guessed.
    #[test]
    fn every_counter_reads_back_from_its_name() {
        let mut all: Vec<Counter> = FIXED.to_vec();
        all.extend(DecodeError::KINDS.iter().map(|k| Counter::Rejected(k)));
        for c in &all {
            assert_eq!(Counter::from_name(&c.name()), Some(*c), "{}", c.name());
        }
        let mut c = Counters::default();
        for (i, counter) in all.iter().enumerate() {
            c.add(*counter, i as u64 + 1);
        }
        let mut names = c.by_name();
        names.insert("rejected_made_up".into(), 4);
        names.insert("from_the_future".into(), 1);
        let (back, unknown) = Counters::from_names(&names);
        assert_eq!(back, c);
        assert_eq!(unknown, ["from_the_future", "rejected_made_up"]);
    }

    /// Each decode error's counter kind is one that reads back.
    #[test]
    fn every_decode_error_kind_is_listed() {
        let errors = [
            DecodeError::Oversized { size: 2, limit: 1 },
            DecodeError::Malformed("x".into()),
            DecodeError::MissingHeader,
            DecodeError::ForeignRun {
                got: "a".into(),
                want: "b".into(),
            },
            DecodeError::ForeignConfig { got: 1, want: 2 },
            DecodeError::Shape {
                field: "f",
                got: vec![1],
                want: vec![2],
            },
            DecodeError::Invalid {
                field: "f",
                why: "x".into(),
            },
            DecodeError::OutOfRange {
                field: "f",
                index: 0,
                value: 2.0,
                bound: 1.0,
            },
        ];
        let kinds: Vec<&str> = errors.iter().map(DecodeError::kind).collect();
        assert_eq!(kinds, DecodeError::KINDS);
    }
}
