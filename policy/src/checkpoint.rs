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
pub const MODEL_FORMAT_VERSION: u32 = 1;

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
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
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

/// Writes `model` and `meta` (weights first, then the sidecar that makes them visible).
pub fn save_model(stem: &Path, model: &ActorCritic, meta: &ModelMeta) -> Result<(), CheckpointError> {
    let (weights, sidecar) = model_paths(stem);
    write_atomic(&weights, &weights_bytes(model)?)?;
    let json = serde_json::to_vec_pretty(meta).map_err(|e| CheckpointError::Metadata {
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
    let meta: ModelMeta = serde_json::from_slice(&text).map_err(|e| CheckpointError::Metadata {
        path: sidecar.clone(),
        message: e.to_string(),
    })?;
    let bytes = std::fs::read(&weights).map_err(|source| CheckpointError::Io {
        path: weights.clone(),
        source,
    })?;
    let model = model_from_bytes(&bytes, &meta, expected_layout, expected_sim, device)?;
    Ok((model, meta))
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
