//! The learner's state machine, shared by `dynamite train` (one process) and the learner
//! service (chunks from the bus): the model, our Adam, the observation normalizer, the
//! adaptive learning rate, iteration and env-step counters and the update's shuffling stream;
//! one PPO + aux update per call; checkpoints (model file + training-state files, written
//! atomically) and resume from the newest complete one.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use candle_core::{Device, Tensor};
use policy::checkpoint::{MODEL_FORMAT_VERSION, ModelMeta, load_model, save_model};
use policy::{ActorCritic, ModelKind, ObsNormalizer, PolicyConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::ppo::{GradientFlow, PpoConfig, UpdateStats, gradient_flow, ppo_update, select};
use rollout::RolloutStorage;

use crate::{Adam, AdamParams};

/// What a trainer is built from.
#[derive(Debug, Clone)]
pub struct TrainerSetup {
    /// The policy.
    pub model: PolicyConfig,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// Run seed (weights init and the update's shuffling stream).
    pub seed: u64,
    /// Simulation identity stored in checkpoints (`task/gains/rewards`).
    pub sim_preset: String,
    /// Observation layout stored in checkpoints.
    pub obs_layout: Vec<String>,
}

impl TrainerSetup {
    /// The setup of run `cfg` whose checkpoints carry simulation identity `sim_identity`.
    pub fn for_run(cfg: &spec::RunConfig, sim_identity: &str) -> Self {
        Self {
            model: cfg.model.clone(),
            ppo: cfg.ppo.clone(),
            seed: cfg.train.seed,
            sim_preset: sim_identity.to_string(),
            obs_layout: spec::obs_layout(),
        }
    }
}

/// The training-state sidecar written next to every model file.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    /// Iterations completed.
    pub iteration: u64,
    /// Env steps consumed.
    pub env_steps: u64,
    /// Current learning rate.
    pub learning_rate: f64,
    /// Adam steps taken.
    pub adam_step: u64,
    /// The update's shuffling stream.
    pub rng: ChaCha8Rng,
    /// CRC-32 of the optimizer moments file (`None` in files written before it was recorded:
    /// they load unverified).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub moments_crc32: Option<u32>,
    /// State owned by the caller (e.g. the single-process trainer's action stream).
    #[serde(default)]
    pub extra: serde_json::Value,
}

/// One update's report.
#[derive(Debug, Clone)]
pub struct UpdateReport {
    /// Loss statistics.
    pub stats: UpdateStats,
    /// Gradient-flow diagnostics (on the iterations they are due).
    pub gradient_flow: Vec<GradientFlow>,
    /// Seconds in the update (GAE, batch, epochs, normalizer).
    pub seconds: f64,
    /// Mean action standard deviation after the update.
    pub action_std: f32,
    /// Env steps (samples) the update trained on.
    pub env_steps: u64,
}

/// The learner's state.
pub struct Trainer {
    setup: TrainerSetup,
    model: ActorCritic,
    adam: Adam,
    normalizer: ObsNormalizer,
    learning_rate: f64,
    iteration: u64,
    env_steps: u64,
    rng: ChaCha8Rng,
}

fn train_state_paths(stem: &Path) -> (PathBuf, PathBuf) {
    (
        stem.with_extension("train.safetensors"),
        stem.with_extension("train.json"),
    )
}

/// Writes `bytes` to `path` atomically ([`policy::checkpoint::write_atomic`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    Ok(policy::checkpoint::write_atomic(path, bytes)?)
}

/// A run continued from its newest complete checkpoint.
pub struct Resumed {
    /// The trainer as saved.
    pub trainer: Trainer,
    /// The caller's extra state saved with it.
    pub extra: serde_json::Value,
    /// The checkpoint's stem.
    pub stem: PathBuf,
}

/// Continues the run in `dir` from its newest complete checkpoint, after checking that `cfg`
/// is the run's configuration (`dynamite train --resume` and the learner service).
pub fn resume_run(cfg: &spec::RunConfig, dir: &Path, setup: TrainerSetup) -> anyhow::Result<Resumed> {
    cfg.check_resume(dir)?;
    let ckpt = dir.join("ckpt");
    let stem = latest_checkpoint(&ckpt)?.with_context(|| format!("no complete checkpoint in {}", ckpt.display()))?;
    let (trainer, extra) = Trainer::resume(setup, &stem)?;
    Ok(Resumed { trainer, extra, stem })
}

/// Starts run directory `dir`: its `ckpt/` and its resolved `config.toml`, and a fresh trainer.
pub fn start_run(cfg: &spec::RunConfig, dir: &Path, setup: TrainerSetup) -> anyhow::Result<Trainer> {
    std::fs::create_dir_all(dir.join("ckpt")).with_context(|| format!("creating {}", dir.display()))?;
    let config = dir.join("config.toml");
    std::fs::write(&config, cfg.to_toml()?).with_context(|| format!("writing {}", config.display()))?;
    Trainer::new(setup)
}

/// The curriculum scale a checkpoint's extra state saved (`randomization_scale`), if any.
pub fn saved_randomization_scale(extra: &serde_json::Value) -> Option<f32> {
    extra
        .get("randomization_scale")
        .and_then(serde_json::Value::as_f64)
        .map(|s| s as f32)
}

/// The stem of version `iteration`'s checkpoint in `ckpt_dir` (`ckpt/v001500`), zero-padded to
/// six digits so that a directory listing reads in order (`latest_checkpoint` orders by the
/// number itself).
pub fn checkpoint_stem_of(ckpt_dir: &Path, iteration: u64) -> PathBuf {
    ckpt_dir.join(format!("v{iteration:06}"))
}

/// The iteration a checkpoint stem names (`ckpt/v001500` -> 1500); `None` for a name
/// [`checkpoint_stem_of`] does not write.
pub fn checkpoint_iteration(stem: &Path) -> Option<u64> {
    stem.file_name()?.to_str()?.strip_prefix('v')?.parse().ok()
}

/// The newest checkpoint stem in `ckpt_dir` whose model and training state are both complete.
pub fn latest_checkpoint(ckpt_dir: &Path) -> anyhow::Result<Option<PathBuf>> {
    if !ckpt_dir.exists() {
        return Ok(None);
    }
    let mut stems: Vec<PathBuf> = std::fs::read_dir(ckpt_dir)?
        .flatten()
        .map(|e| e.path())
        .filter_map(|p| {
            p.to_str()
                .and_then(|s| s.strip_suffix(".train.json"))
                .map(PathBuf::from)
        })
        .filter(|stem| policy::checkpoint::model_paths(stem).1.exists())
        .collect();
    // By the iteration the name holds, not its spelling: past 999,999 the padding runs out.
    stems.sort_by_key(|stem| (checkpoint_iteration(stem), stem.clone()));
    Ok(stems.pop())
}

impl Trainer {
    /// A fresh trainer: initialized weights, identity normalizer, iteration 0.
    pub fn new(setup: TrainerSetup) -> anyhow::Result<Self> {
        let model = ActorCritic::new(&setup.model, setup.seed, &Device::Cpu)?;
        let adam = Adam::new(model.named_vars(), AdamParams::default())?;
        Ok(Self {
            normalizer: ObsNormalizer::new(setup.model.obs_dim),
            learning_rate: setup.ppo.learning_rate,
            rng: ChaCha8Rng::seed_from_u64(setup.seed ^ 0x0bad_5eed_0fab),
            iteration: 0,
            env_steps: 0,
            model,
            adam,
            setup,
        })
    }

    /// The trainer saved at `stem`, and the caller's extra state.
    pub fn resume(setup: TrainerSetup, stem: &Path) -> anyhow::Result<(Self, serde_json::Value)> {
        let (model, meta) = load_model(stem, &setup.obs_layout, Some(&setup.sim_preset), &Device::Cpu)?;
        if meta.policy != setup.model {
            anyhow::bail!(
                "{}: the checkpoint's model configuration differs from the run's",
                stem.display()
            );
        }
        let (tensors, json) = train_state_paths(stem);
        let state: TrainState =
            serde_json::from_slice(&std::fs::read(&json)?).map_err(|e| anyhow::anyhow!("{}: {e}", json.display()))?;
        if state.iteration != meta.policy_version {
            anyhow::bail!(
                "{}: training state is for iteration {}, weights for {}",
                stem.display(),
                state.iteration,
                meta.policy_version
            );
        }
        let bytes = std::fs::read(&tensors).with_context(|| format!("reading {}", tensors.display()))?;
        if let Some(expected) = state.moments_crc32
            && policy::checkpoint::crc32(&bytes) != expected
        {
            anyhow::bail!(
                "{}: the CRC-32 is {:08x}, {} says {expected:08x}: the file is corrupt",
                tensors.display(),
                policy::checkpoint::crc32(&bytes),
                json.display()
            );
        }
        let moments: HashMap<String, Tensor> = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        let mut adam = Adam::new(model.named_vars(), AdamParams::default())?;
        adam.load_state(&moments, state.adam_step)?;
        let trainer = Self {
            setup,
            model,
            adam,
            normalizer: meta.normalizer,
            learning_rate: state.learning_rate,
            iteration: state.iteration,
            env_steps: state.env_steps,
            rng: state.rng,
        };
        Ok((trainer, state.extra))
    }

    /// The model (its weights are the current version).
    pub fn model(&self) -> &ActorCritic {
        &self.model
    }

    /// The normalizer to freeze for the next rollout.
    pub fn normalizer(&self) -> &ObsNormalizer {
        &self.normalizer
    }

    /// Iterations completed (= the version of the current weights).
    pub fn iteration(&self) -> u64 {
        self.iteration
    }

    /// Env steps consumed so far.
    pub fn env_steps(&self) -> u64 {
        self.env_steps
    }

    /// Current learning rate.
    pub fn learning_rate(&self) -> f64 {
        self.learning_rate
    }

    /// The model file's metadata for the current version.
    pub fn meta(&self) -> ModelMeta {
        ModelMeta {
            format_version: MODEL_FORMAT_VERSION,
            policy_version: self.iteration,
            policy: self.setup.model.clone(),
            normalizer: self.normalizer.clone(),
            obs_layout: self.setup.obs_layout.clone(),
            sim_preset: self.setup.sim_preset.clone(),
            // Set by `save_model` from the bytes it writes.
            weights_crc32: None,
        }
    }

    /// One PPO + aux update on a rollout collected with the current version and the normalizer
    /// as it was frozen for it, at randomization-curriculum scale `curriculum_scale` (which picks
    /// the entropy coefficient, `PpoConfig::entropy_coef_at`; 1 without a curriculum); then the
    /// normalizer learns from the rollout's raw observations.
    pub fn update(
        &mut self,
        storage: &RolloutStorage,
        last_values: &[f32],
        curriculum_scale: f32,
    ) -> anyhow::Result<UpdateReport> {
        let t0 = Instant::now();
        let ppo = &PpoConfig {
            entropy_coef: self.setup.ppo.entropy_coef_at(curriculum_scale),
            ..self.setup.ppo.clone()
        };
        let log_std: Vec<f32> = self.model.log_std().to_vec1()?;
        let batch = crate::to_batch(storage, &self.normalizer, last_values, &log_std, ppo)?;
        let iteration = self.iteration + 1;
        let want_flow = self.setup.model.kind == ModelKind::Dynamite
            && ppo.grad_flow_every > 0
            && iteration % ppo.grad_flow_every == 1 % ppo.grad_flow_every;
        let flow = if want_flow {
            let rows = (batch.old_log_prob.dim(0)? / ppo.minibatches).max(1);
            let idx = Tensor::arange(0u32, rows as u32, &Device::Cpu)?;
            let mb = select(&batch, &idx)?;
            gradient_flow(&self.model, &mb, ppo, &self.setup.model.factor_target_dims, "encoder.")?
        } else {
            Vec::new()
        };
        let stats = ppo_update(
            &self.model,
            &mut self.adam,
            &batch,
            ppo,
            self.learning_rate,
            &mut self.rng,
        )?;
        if stats.skipped_nonfinite > 0 {
            tracing::warn!(
                "iteration {iteration}: {} minibatches with a non-finite loss or gradient skipped",
                stats.skipped_nonfinite
            );
        }
        self.learning_rate = stats.learning_rate;
        self.normalizer.update(&storage.obs);
        self.iteration = iteration;
        let env_steps = (storage.t * storage.n) as u64;
        self.env_steps += env_steps;
        let std: Vec<f32> = self.model.log_std().exp()?.to_vec1()?;
        Ok(UpdateReport {
            stats,
            gradient_flow: flow,
            seconds: t0.elapsed().as_secs_f64(),
            action_std: std.iter().sum::<f32>() / std.len().max(1) as f32,
            env_steps,
        })
    }

    /// The stem `save` writes the current version to.
    pub fn checkpoint_stem(&self, ckpt_dir: &Path) -> PathBuf {
        checkpoint_stem_of(ckpt_dir, self.iteration)
    }

    /// Writes the model file and the training state of the current version to
    /// `ckpt_dir/v<iteration>`; returns the stem.
    pub fn save(&self, ckpt_dir: &Path, extra: serde_json::Value) -> anyhow::Result<PathBuf> {
        std::fs::create_dir_all(ckpt_dir)?;
        let stem = self.checkpoint_stem(ckpt_dir);
        // Training state first: a model file only counts once its state is complete.
        let (tensors, json) = train_state_paths(&stem);
        let moments = safetensors::serialize(self.adam.state_tensors()?, None)
            .map_err(|e| anyhow::anyhow!("serializing the optimizer moments: {e}"))?;
        write_atomic(&tensors, &moments)?;
        let state = TrainState {
            iteration: self.iteration,
            env_steps: self.env_steps,
            learning_rate: self.learning_rate,
            adam_step: self.adam.step,
            rng: self.rng.clone(),
            moments_crc32: Some(policy::checkpoint::crc32(&moments)),
            extra,
        };
        write_atomic(&json, &serde_json::to_vec(&state)?)?;
        save_model(&stem, &self.model, &self.meta())?;
        Ok(stem)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checkpoint_stems_name_their_iteration() {
        let dir = Path::new("runs/x/ckpt");
        for it in [0, 25, 1500, 999_999, 1_000_000] {
            assert_eq!(checkpoint_iteration(&checkpoint_stem_of(dir, it)), Some(it));
        }
        assert_eq!(checkpoint_stem_of(dir, 1500), dir.join("v001500"));
        for foreign in ["best", "v", "vx12", "001500", "v-3"] {
            assert_eq!(checkpoint_iteration(&dir.join(foreign)), None, "{foreign}");
        }
    }

    #[test]
    fn the_latest_checkpoint_is_the_highest_iteration_with_its_state_complete() {
        let dir = std::env::temp_dir().join(format!("dynamite-latest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let write = |it: u64, complete: bool| {
            let stem = checkpoint_stem_of(&dir, it);
            std::fs::write(train_state_paths(&stem).1, "{}").expect("train state");
            if complete {
                std::fs::write(policy::checkpoint::model_paths(&stem).1, "{}").expect("model sidecar");
            }
        };
        assert_eq!(latest_checkpoint(&dir).expect("listing"), None);
        for it in [25, 300, 999_999, 1_000_000] {
            write(it, true);
        }
        write(1_000_025, false);
        // 1,000,000 outgrows the padding ("v1000000" < "v999999" as text) and still wins; the
        // newer checkpoint whose model file is missing does not count.
        assert_eq!(
            latest_checkpoint(&dir).expect("listing"),
            Some(checkpoint_stem_of(&dir, 1_000_000))
        );
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
