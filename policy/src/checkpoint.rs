//! Model files: weights (safetensors, keys = parameter names) plus a JSON sidecar with
//! everything needed to use them correctly (model config, normalizer, observation/action layout,
//! simulation preset). Written atomically (temp file + rename) and validated on load, so a
//! mismatch is a clear error rather than garbage actions.

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::model::{ActorCritic, PolicyConfig};
use crate::normalizer::ObsNormalizer;

/// Version of the model-file format.
///
/// * 3: the sidecar carries the CRC-32 of the weights file (`weights_crc32`), checked on load.
/// * 2: `policy.heads` says what the heads of a history model read (`HeadInput`).
/// * 1: `policy.heads_use_latent`; DynaMITE's heads read `[h ; z]` (as in the study's code) or,
///   when false, `h`. Read by migrating to 2 with exactly that meaning, never as the new default.
pub const MODEL_FORMAT_VERSION: u32 = 3;

/// The CRC-32 (IEEE) of a file's bytes: what a sidecar records and a reader checks, so that a
/// flipped bit is an error rather than a different policy.
pub fn crc32(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// Errors reading or writing model files.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// File system.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Malformed sidecar.
    #[error("{path}: malformed metadata: {message}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The file's bytes are not the ones its sidecar's checksum was computed from.
    #[error("{path}: {message}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The checksums.
        message: String,
    },
    /// The file does not fit what the caller runs.
    #[error("checkpoint mismatch: {0}")]
    Mismatch(String),
    /// Tensor errors (missing or misshapen weights).
    #[error("weights: {0}")]
    Weights(#[from] candle_core::Error),
}

/// The JSON sidecar of a model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    /// Format version.
    pub format_version: u32,
    /// Policy (weights) version: the learner iteration that produced it.
    pub policy_version: u64,
    /// Model hyperparameters.
    pub policy: PolicyConfig,
    /// Normalizer frozen for this version.
    pub normalizer: ObsNormalizer,
    /// Observation layout (slice names), as the simulator defines it.
    pub obs_layout: Vec<String>,
    /// Simulation identity: task, gains and reward presets, e.g. `flat/train/isaaclab`.
    pub sim_preset: String,
    /// CRC-32 of the weights file, set by [`save_model`]. `None` in a format-2 file (written
    /// before checksums; such files load unverified) and in the metadata of a bus message,
    /// whose bytes carry their own checksum.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights_crc32: Option<u32>,
}

impl ModelMeta {
    /// Parses a sidecar, migrating older format versions to the current one.
    pub fn from_json(bytes: &[u8]) -> Result<Self, String> {
        let mut value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| e.to_string())?;
        let version = value.get("format_version").and_then(serde_json::Value::as_u64);
        if version == Some(1) {
            migrate_v1(&mut value)?;
        } else if version == Some(2) {
            // Format 2 differs only in having no checksum: it reads as unverified.
            value["format_version"] = MODEL_FORMAT_VERSION.into();
        } else if version == Some(u64::from(MODEL_FORMAT_VERSION)) && value.get("weights_crc32").is_none() {
            return Err(format!(
                "format {MODEL_FORMAT_VERSION} metadata without `weights_crc32`"
            ));
        }
        let mut meta: Self = serde_json::from_value(value).map_err(|e| e.to_string())?;
        // As a config reads them: the study's heads spelled out are the keys' absence.
        if meta.policy.is_recurrent() {
            meta.policy.forget_study_lstm_heads();
        } else {
            meta.policy.forget_study_head_layers();
        }
        Ok(meta)
    }
}

/// Format 1 → 3: `policy.heads_use_latent` becomes the head input it meant, `[h ; z]` or `h`
/// (models without a latent read `h` either way); like format 2, no checksum.
fn migrate_v1(value: &mut serde_json::Value) -> Result<(), String> {
    let policy = value
        .get_mut("policy")
        .and_then(serde_json::Value::as_object_mut)
        .ok_or("format 1 metadata without a `policy` object")?;
    let used_latent = policy
        .remove("heads_use_latent")
        .map(|v| v.as_bool().ok_or("`policy.heads_use_latent` is not a boolean"))
        .transpose()?
        .unwrap_or(true);
    let is_dynamite = policy.get("kind").and_then(serde_json::Value::as_str) == Some("dynamite");
    let heads = if is_dynamite && used_latent {
        "pooled_latent"
    } else {
        "pooled"
    };
    policy.insert("heads".into(), heads.into());
    value["format_version"] = MODEL_FORMAT_VERSION.into();
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file beside it (`<name>.<ext>.tmp`) and a rename,
/// so a reader sees the old file or the new one, never a part. Every file a run writes that a
/// later process reads goes through here.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    let io = |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Paths of the two files of a model named `stem` (e.g. `ckpt/v000100`).
pub fn model_paths(stem: &Path) -> (PathBuf, PathBuf) {
    (stem.with_extension("safetensors"), stem.with_extension("json"))
}

/// The model's variables as a safetensors buffer (the bytes of its `.safetensors` file).
pub fn weights_bytes(model: &ActorCritic) -> Result<Vec<u8>, CheckpointError> {
    let tensors: Vec<(String, candle_core::Tensor)> = model
        .named_vars()
        .into_iter()
        .map(|(k, v)| (k, v.as_tensor().clone()))
        .collect();
    safetensors::serialize(tensors, None).map_err(|e| CheckpointError::Mismatch(format!("serializing weights: {e}")))
}

/// Writes `model` and `meta` (weights first, then the sidecar that makes them visible, with the
/// weights' checksum).
pub fn save_model(stem: &Path, model: &ActorCritic, meta: &ModelMeta) -> Result<(), CheckpointError> {
    let (weights, sidecar) = model_paths(stem);
    let bytes = weights_bytes(model)?;
    write_atomic(&weights, &bytes)?;
    let meta = ModelMeta {
        weights_crc32: Some(crc32(&bytes)),
        ..meta.clone()
    };
    let json = serde_json::to_vec_pretty(&meta).map_err(|e| CheckpointError::Metadata {
        path: sidecar.clone(),
        message: e.to_string(),
    })?;
    write_atomic(&sidecar, &json)
}

/// Reads a model, checking it against the observation layout and simulation the caller runs.
pub fn load_model(
    stem: &Path,
    expected_layout: &[String],
    expected_sim: Option<&str>,
    device: &Device,
) -> Result<(ActorCritic, ModelMeta), CheckpointError> {
    let (weights, sidecar) = model_paths(stem);
    let text = std::fs::read(&sidecar).map_err(|source| CheckpointError::Io {
        path: sidecar.clone(),
        source,
    })?;
    let meta = ModelMeta::from_json(&text).map_err(|message| CheckpointError::Metadata {
        path: sidecar.clone(),
        message,
    })?;
    let bytes = std::fs::read(&weights).map_err(|source| CheckpointError::Io {
        path: weights.clone(),
        source,
    })?;
    if meta.weights_crc32.is_none() {
        tracing::warn!(
            "{}: written before model files carried a checksum: loaded unverified",
            sidecar.display()
        );
    }
    check_crc32(&bytes, &meta).map_err(|message| CheckpointError::Corrupt {
        path: weights.clone(),
        message,
    })?;
    let model = build_model(&bytes, &meta, expected_layout, expected_sim, device)?;
    Ok((model, meta))
}

/// Checks weights against the checksum their metadata records (if it records one).
fn check_crc32(bytes: &[u8], meta: &ModelMeta) -> Result<(), String> {
    match meta.weights_crc32 {
        Some(expected) if crc32(bytes) != expected => Err(format!(
            "the weights' CRC-32 is {:08x}, the metadata says {expected:08x}: corrupt",
            crc32(bytes)
        )),
        _ => Ok(()),
    }
}

/// Builds the model `meta` describes from a safetensors buffer, checking it against the
/// observation layout and simulation the caller runs, and every tensor's name and shape.
pub fn model_from_bytes(
    bytes: &[u8],
    meta: &ModelMeta,
    expected_layout: &[String],
    expected_sim: Option<&str>,
    device: &Device,
) -> Result<ActorCritic, CheckpointError> {
    check_crc32(bytes, meta).map_err(CheckpointError::Mismatch)?;
    build_model(bytes, meta, expected_layout, expected_sim, device)
}

/// [`model_from_bytes`] after the checksum: the checks of the metadata, then the tensors.
fn build_model(
    bytes: &[u8],
    meta: &ModelMeta,
    expected_layout: &[String],
    expected_sim: Option<&str>,
    device: &Device,
) -> Result<ActorCritic, CheckpointError> {
    if meta.format_version != MODEL_FORMAT_VERSION {
        return Err(CheckpointError::Mismatch(format!(
            "format version {} (this build reads {MODEL_FORMAT_VERSION})",
            meta.format_version
        )));
    }
    if meta.obs_layout != expected_layout {
        return Err(CheckpointError::Mismatch(format!(
            "observation layout {:?}, expected {:?}",
            meta.obs_layout, expected_layout
        )));
    }
    if let Some(sim) = expected_sim
        && sim != meta.sim_preset
    {
        return Err(CheckpointError::Mismatch(format!(
            "trained on `{}`, evaluating `{sim}`",
            meta.sim_preset
        )));
    }
    if meta.normalizer.dim() != meta.policy.obs_dim {
        return Err(CheckpointError::Mismatch(
            "normalizer and model disagree on the observation size".into(),
        ));
    }
    let model = ActorCritic::new(&meta.policy, 0, device)?;
    let file = candle_core::safetensors::load_buffer(bytes, device)?;
    let vars = model.named_vars();
    if file.len() != vars.len() {
        return Err(CheckpointError::Mismatch(format!(
            "{} tensors in file, model has {}",
            file.len(),
            vars.len()
        )));
    }
    for (name, var) in vars {
        let t = file
            .get(&name)
            .ok_or_else(|| CheckpointError::Mismatch(format!("missing tensor `{name}`")))?;
        if t.dims() != var.dims() {
            return Err(CheckpointError::Mismatch(format!(
                "`{name}` has shape {:?}, expected {:?}",
                t.dims(),
                var.dims()
            )));
        }
        if t.flatten_all()?.to_vec1::<f32>()?.iter().any(|x| !x.is_finite()) {
            return Err(CheckpointError::Mismatch(format!("`{name}` holds non-finite values")));
        }
        var.set(t)?;
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Tensor;

    fn meta(model: &ActorCritic) -> ModelMeta {
        ModelMeta {
            format_version: MODEL_FORMAT_VERSION,
            policy_version: 7,
            policy: model.config().clone(),
            normalizer: ObsNormalizer::new(48),
            obs_layout: vec!["a".into(), "b".into()],
            sim_preset: "flat/train/isaaclab".into(),
            weights_crc32: None,
        }
    }

    fn tmpdir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("dynamite-ckpt-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir
    }

    #[test]
    fn a_saved_model_loads_back_identical_and_leaves_no_temp_files() -> Result<(), CheckpointError> {
        let dir = tmpdir("roundtrip");
        let model = ActorCritic::new(&PolicyConfig::default(), 1, &Device::Cpu)?;
        let stem = dir.join("v000007");
        save_model(&stem, &model, &meta(&model))?;
        let (loaded, m) = load_model(
            &stem,
            &["a".into(), "b".into()],
            Some("flat/train/isaaclab"),
            &Device::Cpu,
        )?;
        assert_eq!(m.policy_version, 7);
        let x = Tensor::ones((3, 48), candle_core::DType::F32, &Device::Cpu)?;
        let (a, b): (Vec<f32>, Vec<f32>) = (
            model.forward(&x)?.value.to_vec1()?,
            loaded.forward(&x)?.value.to_vec1()?,
        );
        assert_eq!(a, b);
        let leftovers = std::fs::read_dir(&dir).map_err(|source| CheckpointError::Io {
            path: dir.clone(),
            source,
        })?;
        assert!(
            leftovers
                .flatten()
                .all(|e| !e.file_name().to_string_lossy().ends_with(".tmp"))
        );
        Ok(())
    }

    /// A format-1 DynaMITE sidecar (every committed DynaMITE checkpoint before the head change)
    /// reads as the `[h ; z]` heads it was trained with, never as the paper's `[o_t ; z]`.
    #[test]
    fn format_1_dynamite_checkpoints_load_with_the_heads_they_were_trained_with() {
        let v1 = |kind: &str, used: bool| {
            let mut cfg = serde_json::to_value(PolicyConfig::default()).expect("serializes");
            let obj = cfg.as_object_mut().expect("object");
            obj.remove("heads");
            obj.insert("kind".into(), kind.into());
            obj.insert("heads_use_latent".into(), used.into());
            let meta = serde_json::json!({
                "format_version": 1, "policy_version": 3, "policy": cfg,
                "normalizer": ObsNormalizer::new(48), "obs_layout": ["a"], "sim_preset": "flat/train/isaaclab",
            });
            ModelMeta::from_json(meta.to_string().as_bytes()).expect("migrates")
        };
        let m = v1("dynamite", true);
        assert_eq!(m.format_version, MODEL_FORMAT_VERSION);
        assert_eq!(m.policy.head_input(), crate::model::HeadInput::PooledLatent);
        assert_eq!(
            v1("dynamite", false).policy.head_input(),
            crate::model::HeadInput::Pooled
        );
        assert_eq!(
            v1("transformer", true).policy.head_input(),
            crate::model::HeadInput::Pooled
        );
        // And the migrated model builds with the old head width: 128 + 24.
        let model = ActorCritic::new(&m.policy, 0, &Device::Cpu).expect("builds");
        let actor_in = model
            .named_vars()
            .into_iter()
            .find(|(n, _)| n == "actor.0.weight")
            .map(|(_, v)| v.dims()[1]);
        assert_eq!(actor_in, Some(152));
    }

    #[test]
    fn mismatched_or_corrupt_checkpoints_are_clear_errors() -> Result<(), CheckpointError> {
        let dir = tmpdir("mismatch");
        let model = ActorCritic::new(&PolicyConfig::default(), 1, &Device::Cpu)?;
        let stem = dir.join("v000007");
        save_model(&stem, &model, &meta(&model))?;
        let layout = ["a".to_string(), "b".to_string()];
        let err = load_model(&stem, &["x".into()], None, &Device::Cpu).expect_err("layout differs");
        assert!(err.to_string().contains("observation layout"), "{err}");
        let err = load_model(&stem, &layout, Some("randomized/train/isaaclab"), &Device::Cpu).expect_err("sim differs");
        assert!(err.to_string().contains("trained on"), "{err}");
        // One flipped bit in a tensor's data: a well-formed file with other weights.
        let weights = stem.with_extension("safetensors");
        let good = std::fs::read(&weights).expect("weights");
        let mut flipped = good.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x04;
        std::fs::write(&weights, &flipped).expect("overwrite");
        let err = load_model(&stem, &layout, None, &Device::Cpu).expect_err("bit flip");
        assert!(err.to_string().contains("CRC-32"), "{err}");
        std::fs::write(&weights, &good).expect("restore");
        load_model(&stem, &layout, None, &Device::Cpu)?;
        // A format-3 sidecar must carry the checksum; a format-2 one loads unverified.
        let sidecar = stem.with_extension("json");
        let mut value: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&sidecar).expect("sidecar")).expect("json");
        value.as_object_mut().expect("object").remove("weights_crc32");
        std::fs::write(&sidecar, value.to_string()).expect("overwrite");
        let err = load_model(&stem, &layout, None, &Device::Cpu).expect_err("no checksum");
        assert!(err.to_string().contains("weights_crc32"), "{err}");
        value["format_version"] = 2.into();
        std::fs::write(&sidecar, value.to_string()).expect("overwrite");
        std::fs::write(&weights, &flipped).expect("overwrite");
        let (_, m) = load_model(&stem, &layout, None, &Device::Cpu)?;
        assert_eq!((m.format_version, m.weights_crc32), (MODEL_FORMAT_VERSION, None));
        std::fs::write(stem.with_extension("safetensors"), b"garbage").expect("overwrite");
        assert!(
            load_model(&stem, &layout, None, &Device::Cpu).is_err(),
            "corrupt weights are rejected"
        );
        std::fs::write(stem.with_extension("json"), b"{").expect("overwrite");
        let err = load_model(&stem, &layout, None, &Device::Cpu).expect_err("bad json");
        assert!(err.to_string().contains("malformed metadata"), "{err}");
        Ok(())
    }
}
