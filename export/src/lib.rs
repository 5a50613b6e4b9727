//! Policies that leave the project: `dynamite export` writes a checkpoint's policy as an ONNX
//! graph (`policy.onnx`, the observation normalizer folded in) and the deployment spec a deploy
//! loop needs (`deploy.json`: joints in action order with default angles, gains and limits; the
//! action and torque laws; the observation terms with units; the command; the timing; where the
//! policy came from), and the project's G1 as MJCF (`mjcf`) for another simulator.
//!
//! Every model kind exports: the MLP, the LSTM (one step, its state in and out), the
//! Transformer and DynaMITE (the history window and its mask in; DynaMITE's latent out too).

pub mod deploy;
pub mod graph;
pub mod mjcf;

/// ONNX's message types, generated from `proto/onnx/onnx.proto3` by prost.
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod onnx {
    include!(concat!(env!("OUT_DIR"), "/onnx.rs"));
}

use std::path::{Path, PathBuf};

use anyhow::Context;
use prost::Message;

pub use deploy::DeploySpec;

/// The files an export wrote.
#[derive(Debug, Clone)]
pub struct Exported {
    /// `policy.onnx`.
    pub onnx: PathBuf,
    /// `deploy.json`.
    pub spec: PathBuf,
    /// The spec written.
    pub deploy: DeploySpec,
}

/// The run configuration beside a checkpoint: `config.toml` in the checkpoint's directory (a
/// committed model) or in the run directory above its `ckpt/`.
pub fn config_beside(stem: &Path) -> anyhow::Result<PathBuf> {
    let dir = stem.parent().unwrap_or(Path::new("."));
    [dir.join("config.toml"), dir.join("..").join("config.toml")]
        .into_iter()
        .find(|p| p.exists())
        .with_context(|| {
            format!(
                "no config.toml beside {} or in its run directory: pass --config",
                stem.display()
            )
        })
}

fn format_on_disk(stem: &Path) -> anyhow::Result<u32> {
    let sidecar = policy::checkpoint::model_paths(stem).1;
    let bytes = std::fs::read(&sidecar).with_context(|| format!("reading {}", sidecar.display()))?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)?;
    value
        .get("format_version")
        .and_then(serde_json::Value::as_u64)
        .map(|v| v as u32)
        .with_context(|| format!("{}: no format_version", sidecar.display()))
}

/// Exports checkpoint `stem`, trained with the run configuration in `config` (a run's
/// `config.toml`), into directory `out`.
pub fn export(stem: &Path, config: &Path, out: &Path) -> anyhow::Result<Exported> {
    let text = std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    let cfg = spec::RunConfig::from_toml(&text).with_context(|| format!("reading {}", config.display()))?;
    let (model, meta) = policy::checkpoint::load_model(stem, &spec::obs_layout(), None, &candle_core::Device::Cpu)
        .with_context(|| format!("loading {}", stem.display()))?;
    let sim = &cfg.sim;
    let task = serde_json::to_value(sim.task.name)?;
    let task = task.as_str().unwrap_or("?");
    let trained_on = format!("{task}/{}/{}", sim.actuation.preset, sim.rewards.preset);
    // The graph comes from the checkpoint's own model description; the run configuration gives
    // the robot, actuation and task facts, so it must be the simulation the policy trained on.
    if trained_on != meta.sim_preset {
        anyhow::bail!(
            "{} describes `{trained_on}`, but {} was trained on `{}`",
            config.display(),
            stem.display(),
            meta.sim_preset
        );
    }
    let doc = format!("dynamite policy v{} ({})", meta.policy_version, meta.sim_preset);
    let graph = graph::policy_graph(&model, &meta.normalizer, &doc)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let onnx = out.join("policy.onnx");
    policy::checkpoint::write_atomic(&onnx, &graph.encode_to_vec())?;
    let mut deploy = DeploySpec::new(&cfg, &meta, &stem.display().to_string(), "policy.onnx")?;
    // The version of the file as written (loading migrates older sidecars in memory).
    deploy.checkpoint.format_version = format_on_disk(stem)?;
    let spec_path = out.join("deploy.json");
    let json = serde_json::to_vec_pretty(&deploy)?;
    policy::checkpoint::write_atomic(&spec_path, &json)?;
    Ok(Exported {
        onnx,
        spec: spec_path,
        deploy,
    })
}

/// Writes the project's G1 as MJCF, `g1_12dof.xml` in `out`, with physics step `dt_s`.
pub fn write_mjcf(out: &Path, dt_s: f32) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("g1_12dof.xml");
    let doc = mjcf::g1_mjcf(&sim::robot::bundled_g1(), dt_s);
    policy::checkpoint::write_atomic(&path, doc.as_bytes())?;
    Ok(path)
}
