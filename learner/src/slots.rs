//! Which actor process owns which env columns: the learner's assignment table, as a pure state
//! machine (no clock, no socket: the service feeds it instants).
//!
//! The batch's `ppo.n_envs` columns are cut into slots of `dist.actor_envs` (the last one
//! smaller if they do not divide); slot `k` is the columns from `k * actor_envs` and actor id
//! `a<k>` (env seeds derive from the column). An actor
//! process joins with a random instance token and may ask for a slot (its `--index`, or the one
//! it held before a learner restart). It gets the slot it asked for when that is free, else the
//! lowest free one; a slot is free when nobody holds it or its holder has been silent for the
//! actor timeout. When every slot is held by a live actor the newcomer is a spare: it asks again
//! and takes over the first slot whose holder falls silent. Chunks and heartbeats count only
//! from a slot's holder, with its token, for its own columns, so one actor's certificate is not
//! enough to write another actor's columns.

use std::time::{Duration, Instant};

/// The holder of a slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Holder {
    instance: u64,
    last_heard: Instant,
}

/// The answer to a join.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Join {
    /// The slot the actor now holds.
    Admitted(usize),
    /// Every slot is held by a live actor.
    Full,
}

/// At most this many spares are remembered (join requests are the one message a stranger's
/// tokens could grow state with; the oldest is forgotten first).
const MAX_SPARES: usize = 256;

/// The assignment table.
#[derive(Debug, Clone)]
pub struct Slots {
    n_envs: usize,
    envs_per_slot: usize,
    holders: Vec<Option<Holder>>,
    timeout: Duration,
    /// Actors told every slot is held, with when they last asked.
    spares: Vec<(u64, Instant)>,
    /// Slots given to a new actor after their holder fell silent.
    takeovers: u64,
}

impl Slots {
    /// Slots of `envs_per_slot` of the `n_envs` columns (at least one), freed after `timeout`
    /// of silence.
    pub fn new(n_envs: usize, envs_per_slot: usize, timeout: Duration) -> Self {
        let n_envs = n_envs.max(1);
        let envs_per_slot = envs_per_slot.clamp(1, n_envs);
        Self {
            n_envs,
            envs_per_slot,
            holders: vec![None; n_envs.div_ceil(envs_per_slot)],
            timeout,
            spares: Vec::new(),
            takeovers: 0,
        }
    }

    /// The spares: actors that asked for a slot within the actor timeout and found every slot
    /// held by a live actor (they keep asking, and take over the first slot that falls silent).
    pub fn spares(&self, now: Instant) -> usize {
        self.spares
            .iter()
            .filter(|(_, asked)| now.saturating_duration_since(*asked) <= self.timeout)
            .count()
    }

    /// How many slots were given to a new actor after their holder fell silent.
    pub fn takeovers(&self) -> u64 {
        self.takeovers
    }

    fn remember_spare(&mut self, instance: u64, now: Instant) {
        let timeout = self.timeout;
        self.spares
            .retain(|&(i, asked)| i != instance && now.saturating_duration_since(asked) <= timeout);
        if self.spares.len() >= MAX_SPARES {
            self.spares.remove(0);
        }
        self.spares.push((instance, now));
    }

    /// The env columns of slot `index`.
    pub fn envs_of(&self, index: usize) -> usize {
        self.envs_per_slot
            .min(self.n_envs.saturating_sub(self.env_offset(index)))
    }

    /// The number of slots.
    pub fn len(&self) -> usize {
        self.holders.len()
    }

    /// Whether there are no slots (never: there is at least one).
    pub fn is_empty(&self) -> bool {
        self.holders.is_empty()
    }

    /// The first env column of slot `index`.
    pub fn env_offset(&self, index: usize) -> usize {
        index * self.envs_per_slot
    }

    fn free(&self, index: usize, now: Instant) -> bool {
        match self.holders[index] {
            None => true,
            Some(h) => now.saturating_duration_since(h.last_heard) > self.timeout,
        }
    }

    /// Joins `instance`, preferring slot `wanted`. Asking again while holding a slot returns
    /// that slot.
    pub fn join(&mut self, instance: u64, wanted: Option<usize>, now: Instant) -> Join {
        if let Some(k) = self
            .holders
            .iter()
            .position(|h| h.is_some_and(|h| h.instance == instance))
        {
            self.holders[k] = Some(Holder {
                instance,
                last_heard: now,
            });
            return Join::Admitted(k);
        }
        let slot = wanted
            .filter(|&k| k < self.holders.len() && self.free(k, now))
            .or_else(|| (0..self.holders.len()).find(|&k| self.free(k, now)));
        match slot {
            Some(k) => {
                if self.holders[k].is_some() {
                    self.takeovers += 1;
                }
                self.spares.retain(|&(i, _)| i != instance);
                self.holders[k] = Some(Holder {
                    instance,
                    last_heard: now,
                });
                Join::Admitted(k)
            }
            None => {
                self.remember_spare(instance, now);
                Join::Full
            }
        }
    }

    /// Whether `instance` holds slot `index`; if it does, it was heard from `now`.
    pub fn heard(&mut self, index: usize, instance: u64, now: Instant) -> bool {
        match self.holders.get_mut(index) {
            Some(Some(h)) if h.instance == instance => {
                h.last_heard = now;
                true
            }
            _ => false,
        }
    }

    /// Whether a chunk of actor `actor_id` with token `instance`, for `n_envs` columns from
    /// `env_offset`, comes from the holder of that slot and covers exactly its columns; if so,
    /// its holder was heard from `now`.
    pub fn admits(&mut self, actor_id: &str, instance: u64, env_offset: usize, n_envs: usize, now: Instant) -> bool {
        let Some(k) = slot_of(actor_id) else { return false };
        k < self.holders.len()
            && env_offset == self.env_offset(k)
            && n_envs == self.envs_of(k)
            && self.heard(k, instance, now)
    }
}

/// The slot of actor id `a<k>`.
pub fn slot_of(actor_id: &str) -> Option<usize> {
    let digits = actor_id.strip_prefix('a')?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || (digits.len() > 1 && digits.starts_with('0'))
    {
        return None;
    }
    digits.parse().ok()
}

/// The actor id of slot `k`.
pub fn actor_id(k: usize) -> String {
    format!("a{k}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn secs(t0: Instant, s: f64) -> Instant {
        t0 + Duration::from_secs_f64(s)
    }

    #[test]
    fn actors_get_the_slot_they_ask_for_or_the_lowest_free_one() {
        let t0 = Instant::now();
        let mut s = Slots::new(8, 2, Duration::from_secs(2));
        assert_eq!(s.len(), 4);
        assert_eq!(s.join(11, Some(2), t0), Join::Admitted(2));
        assert_eq!(
            s.join(12, Some(2), t0),
            Join::Admitted(0),
            "2 is taken: the lowest free"
        );
        assert_eq!(s.join(13, None, t0), Join::Admitted(1));
        assert_eq!(s.join(14, Some(99), t0), Join::Admitted(3), "out of range: any free");
        assert_eq!(s.join(15, None, t0), Join::Full, "a spare");
        assert_eq!(s.join(11, None, t0), Join::Admitted(2), "asking again keeps the slot");
        assert_eq!(s.env_offset(3), 6);
        let uneven = Slots::new(10, 4, Duration::from_secs(2));
        assert_eq!((uneven.len(), uneven.envs_of(0), uneven.envs_of(2)), (3, 4, 2));
    }

    #[test]
    fn a_spare_takes_over_the_slot_of_a_silent_holder_and_the_old_holder_is_refused() {
        let t0 = Instant::now();
        let mut s = Slots::new(4, 2, Duration::from_secs(2));
        assert_eq!(s.join(1, Some(0), t0), Join::Admitted(0));
        assert_eq!(s.join(2, Some(1), t0), Join::Admitted(1));
        assert_eq!(s.join(3, None, secs(t0, 1.0)), Join::Full);
        assert_eq!(s.join(3, None, secs(t0, 1.2)), Join::Full, "asking again");
        assert_eq!(
            (s.spares(secs(t0, 1.5)), s.takeovers()),
            (1, 0),
            "one spare, however often it asks"
        );
        // Holder 1 keeps talking, holder 2 falls silent.
        assert!(s.heard(0, 1, secs(t0, 2.0)));
        assert_eq!(s.join(3, None, secs(t0, 2.5)), Join::Admitted(1));
        assert_eq!((s.spares(secs(t0, 2.5)), s.takeovers()), (0, 1), "the spare took over");
        assert!(!s.heard(1, 2, secs(t0, 2.6)), "the old holder's token no longer counts");
        assert!(s.heard(1, 3, secs(t0, 2.6)));
    }

    #[test]
    fn a_spare_that_stops_asking_is_forgotten_and_strangers_cannot_grow_the_table() {
        let t0 = Instant::now();
        let mut s = Slots::new(2, 2, Duration::from_secs(2));
        assert_eq!(s.join(1, None, t0), Join::Admitted(0));
        assert_eq!(s.join(2, None, t0), Join::Full);
        assert!(s.heard(0, 1, secs(t0, 2.5)));
        assert_eq!(s.spares(secs(t0, 2.5)), 0, "silent for the timeout");
        assert_eq!(s.join(3, None, secs(t0, 2.5)), Join::Full);
        assert_eq!(s.spares.len(), 1, "the silent spare is forgotten when another asks");
        for token in 10..10_000 {
            assert_eq!(s.join(token, None, secs(t0, 2.5)), Join::Full);
        }
        assert_eq!(s.spares(secs(t0, 2.5)), MAX_SPARES);
    }

    #[test]
    fn a_chunk_counts_only_from_the_holder_for_exactly_its_columns() {
        let t0 = Instant::now();
        let mut s = Slots::new(8, 4, Duration::from_secs(2));
        assert_eq!(s.join(7, Some(1), t0), Join::Admitted(1));
        assert!(s.admits("a1", 7, 4, 4, t0));
        assert!(!s.admits("a1", 8, 4, 4, t0), "another token");
        assert!(!s.admits("a1", 7, 0, 4, t0), "another slot's columns");
        assert!(!s.admits("a1", 7, 4, 2, t0), "part of the slot");
        assert!(!s.admits("a0", 7, 0, 4, t0), "a slot it does not hold");
        assert!(!s.admits("evil", 7, 4, 4, t0));
        assert!(!s.admits("a9", 7, 36, 4, t0), "no such slot");
    }

    #[test]
    fn only_canonical_actor_ids_name_slots() {
        assert_eq!(slot_of("a0"), Some(0));
        assert_eq!(slot_of("a12"), Some(12));
        for bad in ["a", "a01", "b1", "a-1", "a1x", "A1", ""] {
            assert_eq!(slot_of(bad), None, "{bad:?}");
        }
        assert_eq!(actor_id(3), "a3");
    }
}
