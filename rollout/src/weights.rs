//! A policy as bytes on the bus and back: the learner's `Weights` broadcast, and the
//! `CheckpointBytes` the evaluator fetches. Both sides are here, so what an actor rebuilds is
//! by construction what the learner sent.

use anyhow::Context;
use candle_core::Device;
use policy::checkpoint::{MODEL_FORMAT_VERSION, ModelMeta, model_from_bytes, weights_bytes};
use policy::{ActorCritic, ObsNormalizer};
use proto::{CheckpointBytes, Header, Weights};

/// How the rollouts of one weights version are collected: the randomization curriculum's
/// scale, and whether pushes follow the task's late regime.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CollectWith {
    /// The randomization curriculum's scale.
    pub randomization_scale: f32,
    /// Whether pushes follow `task.pushes.late`.
    pub late_pushes: bool,
}

/// The weights message of `model` at `version`, with the normalizer frozen for it and how the
/// rollouts of this version are collected; `(epoch, round)` identify the learner process and
/// the re-send.
pub fn weights_message(
    model: &ActorCritic,
    normalizer: &ObsNormalizer,
    version: u64,
    header: &Header,
    (epoch, round): (u64, u32),
    collect: CollectWith,
) -> anyhow::Result<Weights> {
    let safetensors = weights_bytes(model)?;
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
        randomization_scale: collect.randomization_scale,
        late_pushes: collect.late_pushes,
    })
}

/// A policy rebuilt from bytes, with the metadata it was checked against.
#[derive(Debug)]
pub struct ReceivedPolicy {
    /// The model.
    pub model: ActorCritic,
    /// Its metadata: version, configuration, normalizer, observation layout, sim identity.
    pub meta: ModelMeta,
}

/// Rebuilds the policy of a `Weights` message for an env with observation layout `obs_layout`
/// and simulation identity `sim_preset` (a message for other observations is refused).
pub fn policy_from_weights(w: &Weights, obs_layout: &[String], sim_preset: &str) -> anyhow::Result<ReceivedPolicy> {
    let meta = ModelMeta {
        format_version: MODEL_FORMAT_VERSION,
        policy_version: w.version,
        policy: serde_json::from_str(&w.model_json).context("weights: model configuration")?,
        normalizer: serde_json::from_str(&w.normalizer_json).context("weights: normalizer")?,
        obs_layout: obs_layout.to_vec(),
        sim_preset: sim_preset.to_string(),
        // The message's own checksum covers these bytes (checked when it was decoded).
        weights_crc32: None,
    };
    let model = model_from_bytes(&w.safetensors, &meta, obs_layout, Some(sim_preset), &Device::Cpu)?;
    Ok(ReceivedPolicy { model, meta })
}

/// Rebuilds the policy of a checkpoint fetched over the bus (its sidecar migrated if older),
/// checked against `obs_layout` and `sim_preset`.
pub fn policy_from_checkpoint(
    ckpt: &CheckpointBytes,
    obs_layout: &[String],
    sim_preset: &str,
) -> anyhow::Result<ReceivedPolicy> {
    let meta = ModelMeta::from_json(ckpt.meta_json.as_bytes())
        .map_err(anyhow::Error::msg)
        .context("checkpoint metadata")?;
    let model = model_from_bytes(&ckpt.safetensors, &meta, obs_layout, Some(sim_preset), &Device::Cpu)?;
    Ok(ReceivedPolicy { model, meta })
}

/// Wall-clock time in Unix nanoseconds (0 before 1970).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
