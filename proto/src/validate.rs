//! Decoding with validation: every message from the bus goes through here, and anything that
//! does not fit the run is a typed [`DecodeError`] (counted and logged by the receiver, never
//! used).

use prost::Message;

use crate::v1::{
    CheckpointAnnounce, CheckpointBytes, Header, Heartbeat, JoinReply, JoinRequest, Metrics, RunControl, RunSpec,
    Tensor, TrajectoryChunk, Weights,
};

/// Why a message was rejected.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DecodeError {
    /// Larger than the receiver accepts (checked before decoding).
    #[error("message of {size} bytes exceeds the limit of {limit}")]
    Oversized {
        /// Bytes received.
        size: usize,
        /// Limit.
        limit: usize,
    },
    /// Not a protobuf message of the expected type.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// No header.
    #[error("message has no header")]
    MissingHeader,
    /// From another run.
    #[error("message of run {got:?}, expected {want:?}")]
    ForeignRun {
        /// Its run id.
        got: String,
        /// Ours.
        want: String,
    },
    /// From another configuration of this run.
    #[error("message for configuration {got:016x}, expected {want:016x}")]
    ForeignConfig {
        /// Its hash.
        got: u64,
        /// Ours.
        want: u64,
    },
    /// A field does not have the run's shape.
    #[error("field {field}: shape {got:?}, expected {want:?}")]
    Shape {
        /// Field name.
        field: &'static str,
        /// Shape received.
        got: Vec<u32>,
        /// Shape expected.
        want: Vec<u32>,
    },
    /// A field's contents are invalid (non-finite floats, flags not 0/1, bad ids...).
    #[error("field {field}: {why}")]
    Invalid {
        /// Field name.
        field: &'static str,
        /// What is wrong.
        why: String,
    },
    /// A finite value larger than anything the run's envs or models can produce.
    #[error("field {field}: |{value}| at index {index} exceeds the run's bound {bound}")]
    OutOfRange {
        /// Field name.
        field: &'static str,
        /// Flat index of the value in the field.
        index: usize,
        /// The value.
        value: f32,
        /// The bound it exceeds.
        bound: f32,
    },
}

impl DecodeError {
    /// Every [`kind`](Self::kind), so that a counter's name can be read back.
    pub const KINDS: [&'static str; 8] = [
        "oversized",
        "malformed",
        "no_header",
        "foreign_run",
        "foreign_config",
        "shape",
        "invalid",
        "out_of_range",
    ];

    /// A short label for counters (`rejected_<kind>`).
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Oversized { .. } => "oversized",
            Self::Malformed(_) => "malformed",
            Self::MissingHeader => "no_header",
            Self::ForeignRun { .. } => "foreign_run",
            Self::ForeignConfig { .. } => "foreign_config",
            Self::Shape { .. } => "shape",
            Self::Invalid { .. } => "invalid",
            Self::OutOfRange { .. } => "out_of_range",
        }
    }
}

/// Size limits of a receiver.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest message accepted, in bytes.
    pub max_message_bytes: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_message_bytes: 256 << 20,
        }
    }
}

/// The largest magnitudes a chunk's values may have: what the run's envs and models can produce,
/// derived from its configuration (`sim::bounds` and the learner's `chunk_shape`). A finite value
/// beyond one cannot come from the run, and the chunk is rejected as `out_of_range`.
#[derive(Debug, Clone, PartialEq)]
pub struct Magnitudes {
    /// Per observation dimension (`obs`, `next_obs`, `prefix_obs`, time-outs' `final_obs`).
    pub obs: Vec<f32>,
    /// Actions, previous actions and the policy's means.
    pub action: f32,
    /// One step's reward.
    pub reward: f32,
    /// The critic's values (`values`, `bootstrap_values`, time-outs' `value`).
    pub value: f32,
    /// Per factor target (normalized dynamics parameters).
    pub target: Vec<f32>,
    /// The LSTM's cell state (its hidden state is within +-1 by construction).
    pub cell: f32,
}

impl Magnitudes {
    /// No bound beyond finiteness (tests of the shapes alone).
    pub fn unbounded(obs_dim: usize, n_targets: usize) -> Self {
        Self {
            obs: vec![f32::INFINITY; obs_dim],
            action: f32::INFINITY,
            reward: f32::INFINITY,
            value: f32::INFINITY,
            target: vec![f32::INFINITY; n_targets],
            cell: f32::INFINITY,
        }
    }
}

/// What the run expects of a chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkShape {
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Factor targets per sample.
    pub n_targets: usize,
    /// History window length (history models), else 0.
    pub history_len: usize,
    /// LSTM hidden size (recurrent models), else 0.
    pub hidden: usize,
    /// Steps per chunk.
    pub steps: usize,
    /// Most env columns one actor may send.
    pub max_envs: usize,
    /// The largest magnitudes of its values.
    pub bounds: Magnitudes,
}

/// Who a receiver is: the run and configuration it accepts.
#[derive(Debug, Clone)]
pub struct Expect {
    /// Run id.
    pub run_id: String,
    /// Configuration hash.
    pub config_hash: u64,
    /// Size limits.
    pub limits: Limits,
}

fn decode<M: Message + Default>(bytes: &[u8], limits: &Limits) -> Result<M, DecodeError> {
    if bytes.len() > limits.max_message_bytes {
        return Err(DecodeError::Oversized {
            size: bytes.len(),
            limit: limits.max_message_bytes,
        });
    }
    M::decode(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))
}

fn check_header(header: Option<&Header>, expect: &Expect) -> Result<(), DecodeError> {
    let h = header.ok_or(DecodeError::MissingHeader)?;
    if h.run_id != expect.run_id {
        return Err(DecodeError::ForeignRun {
            got: h.run_id.clone(),
            want: expect.run_id.clone(),
        });
    }
    if h.config_hash != expect.config_hash {
        return Err(DecodeError::ForeignConfig {
            got: h.config_hash,
            want: expect.config_hash,
        });
    }
    Ok(())
}

/// A message type that carries a [`Header`].
pub trait Headed: Message + Default {
    /// Its header.
    fn header(&self) -> Option<&Header>;
}

macro_rules! headed {
    ($($t:ty),*) => {$(
        impl Headed for $t {
            fn header(&self) -> Option<&Header> {
                self.header.as_ref()
            }
        }
    )*};
}
headed!(
    RunSpec,
    Weights,
    TrajectoryChunk,
    Heartbeat,
    CheckpointAnnounce,
    CheckpointBytes,
    Metrics,
    RunControl,
    JoinRequest,
    JoinReply
);

/// Decodes a message and checks that it belongs to the expected run and configuration.
pub fn decode_for_run<M: Headed>(bytes: &[u8], expect: &Expect) -> Result<M, DecodeError> {
    let m: M = decode(bytes, &expect.limits)?;
    check_header(m.header(), expect)?;
    Ok(m)
}

/// Decodes a [`RunSpec`] of run `run_id`. Its config hash is what the receiver adopts; the
/// receiver checks it by hashing the configuration it parses from `config_toml`.
pub fn decode_spec(bytes: &[u8], run_id: &str, limits: &Limits) -> Result<RunSpec, DecodeError> {
    let spec: RunSpec = decode(bytes, limits)?;
    let h = spec.header.as_ref().ok_or(DecodeError::MissingHeader)?;
    if h.run_id != run_id {
        return Err(DecodeError::ForeignRun {
            got: h.run_id.clone(),
            want: run_id.to_string(),
        });
    }
    Ok(spec)
}

fn check_checksum(safetensors: &[u8], checksum: u64) -> Result<(), DecodeError> {
    if crate::fnv1a64(safetensors) != checksum {
        return Err(DecodeError::Invalid {
            field: "safetensors",
            why: "checksum mismatch".into(),
        });
    }
    Ok(())
}

/// Decodes weights and checks their checksum.
pub fn decode_weights(bytes: &[u8], expect: &Expect) -> Result<Weights, DecodeError> {
    let w: Weights = decode_for_run(bytes, expect)?;
    check_checksum(&w.safetensors, w.checksum)?;
    if !(0.0..=1.0).contains(&w.randomization_scale) {
        return Err(DecodeError::Invalid {
            field: "randomization_scale",
            why: format!("{} is outside [0, 1]", w.randomization_scale),
        });
    }
    Ok(w)
}

/// Decodes checkpoint bytes and checks their checksum.
pub fn decode_checkpoint(bytes: &[u8], expect: &Expect) -> Result<CheckpointBytes, DecodeError> {
    let c: CheckpointBytes = decode_for_run(bytes, expect)?;
    check_checksum(&c.safetensors, c.checksum)?;
    Ok(c)
}

/// Checks a tensor's shape and that its values are finite; returns the values.
fn shape_of(field: &'static str, t: Option<&Tensor>, want: &[usize]) -> Result<Vec<f32>, DecodeError> {
    let want: Vec<u32> = want.iter().map(|&d| d as u32).collect();
    let got = t.map(|t| t.shape.clone()).unwrap_or_default();
    if got != want {
        return Err(DecodeError::Shape { field, got, want });
    }
    let t = t.ok_or(DecodeError::Shape {
        field,
        got: Vec::new(),
        want: want.clone(),
    })?;
    let values = t.to_f32().ok_or_else(|| DecodeError::Invalid {
        field,
        why: format!("{} bytes for {} floats", t.data.len(), t.numel()),
    })?;
    if values.iter().any(|v| !v.is_finite()) {
        return Err(DecodeError::Invalid {
            field,
            why: "non-finite value".into(),
        });
    }
    Ok(values)
}

/// Checks that value `i` of `values` is within `bound(i)` in magnitude.
fn within(field: &'static str, values: &[f32], bound: impl Fn(usize) -> f32) -> Result<(), DecodeError> {
    match values.iter().enumerate().find(|(i, v)| v.abs() > bound(*i)) {
        Some((index, &value)) => Err(DecodeError::OutOfRange {
            field,
            index,
            value,
            bound: bound(index),
        }),
        None => Ok(()),
    }
}

/// Checks a tensor's shape, and its values against one bound for all.
fn bounded(field: &'static str, t: Option<&Tensor>, want: &[usize], bound: f32) -> Result<(), DecodeError> {
    within(field, &shape_of(field, t, want)?, |_| bound)
}

/// Checks a tensor of observations (last dimension `obs_dim`) against the per-dimension bounds.
fn observations(field: &'static str, t: Option<&Tensor>, want: &[usize], b: &Magnitudes) -> Result<(), DecodeError> {
    let dim = b.obs.len().max(1);
    within(field, &shape_of(field, t, want)?, |i| b.obs[i % dim])
}

fn flags_of(field: &'static str, bytes: &[u8], len: usize) -> Result<(), DecodeError> {
    if bytes.len() != len {
        return Err(DecodeError::Shape {
            field,
            got: vec![bytes.len() as u32],
            want: vec![len as u32],
        });
    }
    if crate::unflags(bytes).is_none() {
        return Err(DecodeError::Invalid {
            field,
            why: "flag bytes must be 0 or 1".into(),
        });
    }
    Ok(())
}

/// Decodes a trajectory chunk and checks every field against the run's shapes.
pub fn decode_chunk(bytes: &[u8], expect: &Expect, shape: &ChunkShape) -> Result<TrajectoryChunk, DecodeError> {
    let c: TrajectoryChunk = decode_for_run(bytes, expect)?;
    check_chunk(&c, shape)?;
    Ok(c)
}

/// Checks a decoded chunk's shapes and contents.
pub fn check_chunk(c: &TrajectoryChunk, s: &ChunkShape) -> Result<(), DecodeError> {
    if !crate::keys::valid_id(&c.actor_id) {
        return Err(DecodeError::Invalid {
            field: "actor_id",
            why: format!("{:?} is not a valid id", c.actor_id),
        });
    }
    let (t, n) = (c.steps as usize, c.n_envs as usize);
    if t != s.steps {
        return Err(DecodeError::Shape {
            field: "steps",
            got: vec![c.steps],
            want: vec![s.steps as u32],
        });
    }
    if n == 0 || n > s.max_envs {
        return Err(DecodeError::Invalid {
            field: "n_envs",
            why: format!("{n} env columns, expected 1..={}", s.max_envs),
        });
    }
    let b = &s.bounds;
    observations("obs", c.obs.as_ref(), &[t, n, s.obs_dim], b)?;
    bounded("actions", c.actions.as_ref(), &[t, n, s.act_dim], b.action)?;
    shape_of("log_probs", c.log_probs.as_ref(), &[t, n])?;
    bounded("values", c.values.as_ref(), &[t, n], b.value)?;
    bounded("means", c.means.as_ref(), &[t, n, s.act_dim], b.action)?;
    bounded("rewards", c.rewards.as_ref(), &[t, n], b.reward)?;
    bounded("prev_actions", c.prev_actions.as_ref(), &[t, n, s.act_dim], b.action)?;
    flags_of("episode_start", &c.episode_start, t * n)?;
    flags_of("terminated", &c.terminated, t * n)?;
    flags_of("truncated", &c.truncated, t * n)?;
    if s.n_targets > 0 {
        let dim = b.target.len().max(1);
        let targets = shape_of("targets", c.targets.as_ref(), &[t, n, s.n_targets])?;
        within("targets", &targets, |i| b.target[i % dim])?;
        shape_of("target_mask", c.target_mask.as_ref(), &[s.n_targets])?;
    }
    if s.history_len > 0 {
        let p = s.history_len - 1;
        observations("prefix_obs", c.prefix_obs.as_ref(), &[n, p, s.obs_dim], b)?;
        bounded(
            "prefix_prev_act",
            c.prefix_prev_act.as_ref(),
            &[n, p, s.act_dim],
            b.action,
        )?;
        flags_of("prefix_first", &c.prefix_first, n * p)?;
        if c.prefix_len.len() != n || c.prefix_len.iter().any(|&l| l as usize > p) {
            return Err(DecodeError::Invalid {
                field: "prefix_len",
                why: format!("{} entries (each <= {p}), expected {n}", c.prefix_len.len()),
            });
        }
    }
    if s.hidden > 0 {
        bounded("h0", c.h0.as_ref(), &[n, s.hidden], 1.0)?;
        bounded("c0", c.c0.as_ref(), &[n, s.hidden], b.cell)?;
    }
    bounded("bootstrap_values", c.bootstrap_values.as_ref(), &[n], b.value)?;
    observations("next_obs", c.next_obs.as_ref(), &[n, s.obs_dim], b)?;
    let truncated = crate::unflags(&c.truncated).unwrap_or_default();
    let terminated = crate::unflags(&c.terminated).unwrap_or_default();
    let mut seen = vec![false; t * n];
    for to in &c.timeouts {
        let (step, env) = (to.step as usize, to.env as usize);
        if step >= t || env >= n {
            return Err(DecodeError::Invalid {
                field: "timeouts",
                why: format!("time-out at step {step} env {env} outside the chunk"),
            });
        }
        let i = step * n + env;
        if !truncated[i] || terminated[i] || seen[i] {
            return Err(DecodeError::Invalid {
                field: "timeouts",
                why: format!("step {step} env {env} is not a (single) time-out"),
            });
        }
        seen[i] = true;
        observations("timeouts.final_obs", to.final_obs.as_ref(), &[s.obs_dim], b)?;
        if !to.value.is_finite() {
            return Err(DecodeError::Invalid {
                field: "timeouts.value",
                why: "non-finite".into(),
            });
        }
        within("timeouts.value", &[to.value], |_| b.value)?;
        if s.hidden > 0 {
            bounded("timeouts.h", to.h.as_ref(), &[s.hidden], 1.0)?;
            bounded("timeouts.c", to.c.as_ref(), &[s.hidden], b.cell)?;
        }
    }
    let n_truncations = (0..t * n).filter(|&i| truncated[i] && !terminated[i]).count();
    if n_truncations != c.timeouts.len() {
        return Err(DecodeError::Invalid {
            field: "timeouts",
            why: format!("{} time-outs flagged, {} carried", n_truncations, c.timeouts.len()),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn expect() -> Expect {
        Expect {
            run_id: "r".into(),
            config_hash: 7,
            limits: Limits::default(),
        }
    }

    #[test]
    fn foreign_and_malformed_messages_are_typed_errors() {
        let hb = Heartbeat {
            header: Some(Header::new("other", 7)),
            ..Default::default()
        };
        let err = decode_for_run::<Heartbeat>(&hb.encode_to_vec(), &expect()).expect_err("rejected");
        assert_eq!(err.kind(), "foreign_run");
        let hb = Heartbeat {
            header: Some(Header::new("r", 8)),
            ..Default::default()
        };
        let err = decode_for_run::<Heartbeat>(&hb.encode_to_vec(), &expect()).expect_err("rejected");
        assert_eq!(err.kind(), "foreign_config");
        let err = decode_for_run::<Heartbeat>(&[0xff, 0xff, 0xff], &expect()).expect_err("rejected");
        assert_eq!(err.kind(), "malformed");
        let err = decode_for_run::<Heartbeat>(&[], &expect()).expect_err("rejected");
        assert_eq!(err.kind(), "no_header");
        let small = Expect {
            limits: Limits { max_message_bytes: 4 },
            ..expect()
        };
        let err = decode_for_run::<Heartbeat>(&[0; 5], &small).expect_err("rejected");
        assert_eq!(err.kind(), "oversized");
    }

    #[test]
    fn a_spec_of_another_run_is_refused() {
        let spec = RunSpec {
            header: Some(Header::new("r", 1)),
            ..Default::default()
        };
        assert!(decode_spec(&spec.encode_to_vec(), "r", &Limits::default()).is_ok());
        let err = decode_spec(&spec.encode_to_vec(), "q", &Limits::default()).expect_err("rejected");
        assert_eq!(err.kind(), "foreign_run");
    }
}

/// The decoder and validator driven by random and mutated bytes: never a panic, and whatever
/// is accepted satisfies every shape check.
#[cfg(test)]
mod fuzz {
    use super::*;
    use crate::{Tensor, Timeout};

    /// A tiny deterministic generator (xorshift64*), so the test needs no extra dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n.max(1) as u64) as usize
        }
    }

    fn shape() -> ChunkShape {
        ChunkShape {
            obs_dim: 3,
            act_dim: 2,
            n_targets: 0,
            history_len: 0,
            hidden: 0,
            steps: 2,
            max_envs: 4,
            bounds: Magnitudes {
                obs: vec![1.0, 2.0, 3.0],
                action: 1.0,
                reward: 1.0,
                value: 1.0,
                target: Vec::new(),
                cell: 1.0,
            },
        }
    }

    fn valid_chunk() -> TrajectoryChunk {
        let (t, n) = (2, 2);
        let f = |shape: &[usize]| Some(Tensor::from_f32(shape, &vec![0.5; shape.iter().product()]));
        let mut truncated = vec![0u8; t * n];
        truncated[3] = 1;
        TrajectoryChunk {
            header: Some(Header::new("r", 7)),
            actor_id: "a0".into(),
            n_envs: n as u32,
            steps: t as u32,
            obs: f(&[t, n, 3]),
            actions: f(&[t, n, 2]),
            log_probs: f(&[t, n]),
            values: f(&[t, n]),
            means: f(&[t, n, 2]),
            rewards: f(&[t, n]),
            prev_actions: f(&[t, n, 2]),
            episode_start: vec![0; t * n],
            terminated: vec![0; t * n],
            truncated,
            bootstrap_values: f(&[n]),
            next_obs: f(&[n, 3]),
            timeouts: vec![Timeout {
                step: 1,
                env: 1,
                final_obs: f(&[3]),
                value: 0.25,
                ..Default::default()
            }],
            ..Default::default()
        }
    }

    fn expect() -> Expect {
        Expect {
            run_id: "r".into(),
            config_hash: 7,
            limits: Limits::default(),
        }
    }

    #[test]
    fn the_reference_chunk_is_valid_and_its_broken_variants_are_not() {
        let good = valid_chunk();
        assert_eq!(
            decode_chunk(&good.encode_to_vec(), &expect(), &shape()),
            Ok(good.clone())
        );
        let mut c = good.clone();
        c.obs = Some(Tensor::from_f32(&[2, 2, 4], &[0.0; 16]));
        assert_eq!(
            decode_chunk(&c.encode_to_vec(), &expect(), &shape())
                .expect_err("rejected")
                .kind(),
            "shape"
        );
        let mut c = good.clone();
        c.timeouts.clear();
        assert_eq!(
            decode_chunk(&c.encode_to_vec(), &expect(), &shape())
                .expect_err("rejected")
                .kind(),
            "invalid"
        );
        let mut c = good.clone();
        c.rewards = Some(Tensor::from_f32(&[2, 2], &[0.0, f32::NAN, 0.0, 0.0]));
        assert_eq!(
            decode_chunk(&c.encode_to_vec(), &expect(), &shape())
                .expect_err("rejected")
                .kind(),
            "invalid"
        );
        // Finite values beyond the run's bounds: each field's own bound, per observation dimension.
        for (field, mutate) in [
            (
                "rewards",
                (|c: &mut TrajectoryChunk| c.rewards = Some(Tensor::from_f32(&[2, 2], &[0.0, 3e38, 0.0, 0.0])))
                    as fn(&mut TrajectoryChunk),
            ),
            ("obs", |c| {
                c.obs = Some(Tensor::from_f32(
                    &[2, 2, 3],
                    &[2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                ))
            }),
            ("actions", |c| {
                c.actions = Some(Tensor::from_f32(&[2, 2, 2], &[0.0, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0, 0.0]))
            }),
            ("values", |c| c.timeouts[0].value = 2.0),
            ("next_obs", |c| {
                c.next_obs = Some(Tensor::from_f32(&[2, 3], &[1.5, 0.0, 0.0, 0.0, 0.0, 0.0]))
            }),
        ] {
            let mut c = good.clone();
            mutate(&mut c);
            let err = decode_chunk(&c.encode_to_vec(), &expect(), &shape()).expect_err(field);
            assert_eq!(err.kind(), "out_of_range", "{field}: {err}");
        }
        // 2.5 is within the third dimension's bound of 3, not the first's of 1.
        let mut c = good.clone();
        c.obs = Some(Tensor::from_f32(
            &[2, 2, 3],
            &[0.0, 0.0, 2.5, 0.0, 0.0, 2.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ));
        assert!(decode_chunk(&c.encode_to_vec(), &expect(), &shape()).is_ok());
        let mut c = good;
        c.terminated[0] = 2;
        assert_eq!(
            decode_chunk(&c.encode_to_vec(), &expect(), &shape())
                .expect_err("rejected")
                .kind(),
            "invalid"
        );
    }

    #[test]
    fn random_and_mutated_bytes_never_panic_and_never_pass_unchecked() {
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        let good = valid_chunk().encode_to_vec();
        let mut accepted = 0;
        for i in 0..20_000 {
            let bytes: Vec<u8> = if i % 2 == 0 {
                (0..rng.below(300)).map(|_| rng.next() as u8).collect()
            } else {
                let mut b = good.clone();
                for _ in 0..1 + rng.below(4) {
                    if b.is_empty() {
                        break;
                    }
                    match rng.below(3) {
                        0 => {
                            let k = rng.below(b.len());
                            b[k] = rng.next() as u8;
                        }
                        1 => b.truncate(rng.below(b.len())),
                        _ => {
                            let k = rng.below(b.len());
                            b.insert(k, rng.next() as u8);
                        }
                    }
                }
                b
            };
            if let Ok(c) = decode_chunk(&bytes, &expect(), &shape()) {
                accepted += 1;
                assert!(check_chunk(&c, &shape()).is_ok());
                assert_eq!(c.header.as_ref().map(|h| h.run_id.as_str()), Some("r"));
            }
            let _ = decode_for_run::<Heartbeat>(&bytes, &expect());
            let _ = decode_weights(&bytes, &expect());
            let _ = decode_spec(&bytes, "r", &Limits::default());
        }
        // Most mutations break the message; a few (inside float payloads) keep it valid.
        assert!(accepted < 10_000, "{accepted} accepted");
    }
}
