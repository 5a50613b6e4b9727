//! `dynamite export`: a checkpoint's policy as ONNX plus its deployment spec, and the project's
//! G1 as MJCF (`export`).

use std::path::PathBuf;

/// Arguments of `dynamite export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// Checkpoint stem, e.g. `runs/R/ckpt/v000100` or `docs/checkpoints/flat-mlp/best`.
    #[arg(long)]
    ckpt: Option<PathBuf>,
    /// Output directory (`policy.onnx`, `deploy.json`; `g1_12dof.xml` with `--mjcf`).
    #[arg(long)]
    out: PathBuf,
    /// The run's `config.toml` (default: beside the checkpoint or in its run directory).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also write the project's G1 as MJCF (`g1_12dof.xml`), with the physics step of the
    /// checkpoint's configuration (of the default one without `--ckpt`).
    #[arg(long)]
    mjcf: bool,
}

/// Runs `dynamite export`.
pub fn run(args: &ExportArgs) -> anyhow::Result<()> {
    if args.ckpt.is_none() && !args.mjcf {
        anyhow::bail!("nothing to export: pass --ckpt STEM (the policy), --mjcf (the robot), or both");
    }
    let mut dt_s = sim::SimConfig::default().physics.dt_s;
    if let Some(ckpt) = &args.ckpt {
        let config = match &args.config {
            Some(c) => c.clone(),
            None => export::config_beside(ckpt)?,
        };
        let done = export::export(ckpt, &config, &args.out)?;
        dt_s = done.deploy.control.physics_dt_s;
        println!(
            "exported {} ({} v{}) to {} and {}",
            ckpt.display(),
            done.deploy.model.kind,
            done.deploy.checkpoint.policy_version,
            done.onnx.display(),
            done.spec.display()
        );
    }
    if args.mjcf {
        let path = export::write_mjcf(&args.out, dt_s)?;
        println!("wrote the G1 as MJCF (physics step {dt_s} s) to {}", path.display());
    }
    Ok(())
}
