//! The flags that choose a run's configuration (`--task`, `--gains`, `--rewards`, `--model`,
//! `--config`, `--set`), shared by every command. The configuration system itself (layering,
//! presets, validation, `RunConfig`) is the `spec` crate.

use anyhow::Context;
pub use spec::RunConfig;

/// Which presets and overrides make up a run's configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArgs {
    /// Task preset [default: flat; with `--ckpt`, the checkpoint's].
    #[arg(long, value_parser = ["flat", "push", "randomized", "terrain"])]
    pub task: Option<String>,
    /// Actuation preset [default: train; with `--ckpt`, the checkpoint's].
    #[arg(long, value_parser = ["train", "hold"])]
    pub gains: Option<String>,
    /// Reward preset [default: isaaclab; with `--ckpt`, the checkpoint's].
    #[arg(long, value_parser = ["isaaclab", "unitree"])]
    pub rewards: Option<String>,
    /// Model preset (encoder or ablation) [default: mlp; with `--ckpt`, the checkpoint's kind; a
    /// preset of another kind than the checkpoint's is an error].
    #[arg(long, value_parser = ["mlp", "lstm", "transformer", "dynamite", "no_aux", "no_latent", "single_latent", "aux_only", "depth_1", "depth_4", "seq_len_4", "seq_len_16"])]
    pub model: Option<String>,
    /// A TOML file applied after the presets.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Overrides, e.g. `--set task.pushes.enabled=true` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl ConfigArgs {
    /// The task preset chosen (`flat` when none is).
    pub fn task(&self) -> &str {
        self.task.as_deref().unwrap_or("flat")
    }

    /// The actuation preset chosen (`train` when none is).
    pub fn gains(&self) -> &str {
        self.gains.as_deref().unwrap_or("train")
    }

    /// The reward preset chosen (`isaaclab` when none is).
    pub fn rewards(&self) -> &str {
        self.rewards.as_deref().unwrap_or("isaaclab")
    }

    /// The model preset chosen (`mlp` when none is).
    pub fn model(&self) -> &str {
        self.model.as_deref().unwrap_or("mlp")
    }

    /// The layers these flags choose.
    pub fn layers(&self) -> spec::Layers {
        spec::Layers {
            task: self.task().into(),
            gains: self.gains().into(),
            rewards: self.rewards().into(),
            model: self.model().into(),
            config: self.config.clone(),
            overrides: self.overrides.clone(),
        }
    }

    /// The layers for running checkpoint `stem`: each preset not given as a flag is the one the
    /// checkpoint was trained with (its `task/gains/rewards` and its model kind), so that
    /// `eval --ckpt STEM` needs no other flag. A `--model` preset of another kind than the
    /// checkpoint's model is an error naming both; another task, gains or rewards than the
    /// checkpoint's is refused when the checkpoint loads (its simulation identity).
    pub fn for_checkpoint(&self, stem: &std::path::Path) -> anyhow::Result<spec::Layers> {
        let (_, meta) = policy::checkpoint::load_model(stem, &spec::obs_layout(), None, &candle_core::Device::Cpu)
            .with_context(|| format!("reading {}", stem.display()))?;
        let trained: Vec<&str> = meta.sim_preset.split('/').collect();
        let [task, gains, rewards] = trained[..] else {
            anyhow::bail!(
                "{}: its simulation `{}` is not `task/gains/rewards`",
                stem.display(),
                meta.sim_preset
            );
        };
        let kind = meta.policy.kind;
        let kind_name = |k: policy::ModelKind| format!("{k:?}").to_lowercase();
        let model = match &self.model {
            Some(preset) => {
                let flagged = spec::Layers {
                    task: task.into(),
                    gains: gains.into(),
                    rewards: rewards.into(),
                    model: preset.clone(),
                    ..self.layers()
                }
                .resolve_run()?
                .model
                .kind;
                if flagged != kind {
                    anyhow::bail!(
                        "--model {preset} is a {} model, but {} holds a {} model: leave --model out to use the \
                         checkpoint's",
                        kind_name(flagged),
                        stem.display(),
                        kind_name(kind)
                    );
                }
                preset.clone()
            }
            None => kind_name(kind),
        };
        Ok(spec::Layers {
            task: self.task.clone().unwrap_or_else(|| task.into()),
            gains: self.gains.clone().unwrap_or_else(|| gains.into()),
            rewards: self.rewards.clone().unwrap_or_else(|| rewards.into()),
            model,
            config: self.config.clone(),
            overrides: self.overrides.clone(),
        })
    }

    /// Builds, validates and returns the resolved simulation configuration.
    pub fn resolve(&self) -> anyhow::Result<sim::SimConfig> {
        self.layers().resolve()
    }

    /// Builds, validates and returns the resolved run configuration.
    pub fn resolve_run(&self) -> anyhow::Result<RunConfig> {
        self.layers().resolve_run()
    }
}
