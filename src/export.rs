//! `dynamite export`: a checkpoint's policy as ONNX plus its deployment spec (`export`).

use std::path::PathBuf;

/// Arguments of `dynamite export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Checkpoint stem, e.g. `runs/R/ckpt/v000100` or `docs/checkpoints/flat-mlp/best`.
    #[arg(long)]
    ckpt: PathBuf,
    /// Output directory (`policy.onnx`, `deploy.json`).
    #[arg(long)]
    out: PathBuf,
    /// The run's `config.toml` (default: beside the checkpoint or in its run directory).
    #[arg(long)]
    config: Option<PathBuf>,
}

/// Runs `dynamite export`.
pub fn run(args: &ExportArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(c) => c.clone(),
        None => export::config_beside(&args.ckpt)?,
    };
    let done = export::export(&args.ckpt, &config, &args.out)?;
    println!(
        "exported {} ({} v{}) to {} and {}",
        args.ckpt.display(),
        done.deploy.model.kind,
        done.deploy.checkpoint.policy_version,
        done.onnx.display(),
        done.spec.display()
    );
    Ok(())
}
