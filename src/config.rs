//! The flags that choose a run's configuration (`--task`, `--gains`, `--rewards`, `--model`,
//! `--config`, `--set`), shared by every command. The configuration system itself (layering,
//! presets, validation, `RunConfig`) is the `spec` crate.

pub use spec::RunConfig;

/// Which presets and overrides make up a run's configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArgs {
    /// Task preset.
    #[arg(long, default_value = "flat", value_parser = ["flat", "push", "randomized", "terrain"])]
    pub task: String,
    /// Actuation preset.
    #[arg(long, default_value = "train", value_parser = ["train", "hold"])]
    pub gains: String,
    /// Reward preset.
    #[arg(long, default_value = "isaaclab", value_parser = ["isaaclab", "unitree"])]
    pub rewards: String,
    /// Model preset (encoder or ablation).
    #[arg(long, default_value = "mlp", value_parser = ["mlp", "lstm", "transformer", "dynamite", "no_aux", "no_latent", "single_latent", "aux_only", "depth_1", "depth_4", "seq_len_4", "seq_len_16"])]
    pub model: String,
    /// A TOML file applied after the presets.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Overrides, e.g. `--set task.pushes.enabled=true` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl ConfigArgs {
    /// The layers these flags choose.
    pub fn layers(&self) -> spec::Layers {
        spec::Layers {
            task: self.task.clone(),
            gains: self.gains.clone(),
            rewards: self.rewards.clone(),
            model: self.model.clone(),
            config: self.config.clone(),
            overrides: self.overrides.clone(),
        }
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
