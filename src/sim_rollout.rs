//! A rollout of a zero, random or checkpoint policy into a run directory (`trace.jsonl`,
//! `episodes.jsonl`): what `sim rollout` writes and `sim render` draws.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use rand::{Rng, SeedableRng};
use sim::{ACT_DIM, SimConfig, VecEnv};

use crate::config::ConfigArgs;

/// The policy driving a rollout.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum PolicyKind {
    /// All-zero actions (hold the default pose).
    Zero,
    /// Uniform random actions in [-1, 1].
    Random,
}

/// Arguments shared by rollouts and renders.
#[derive(Debug, clap::Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Control steps (50 Hz).
    #[arg(long, default_value_t = 1000)]
    steps: usize,
    /// Number of envs.
    #[arg(long, default_value_t = 1)]
    envs: usize,
    /// Simulation threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Policy.
    #[arg(long, value_enum, default_value_t = PolicyKind::Zero)]
    policy: PolicyKind,
    /// Act with this checkpoint's mean action instead (overrides `--policy`).
    #[arg(long)]
    ckpt: Option<PathBuf>,
    /// Output directory (default `runs/rollout-<task>-<seed>`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Creates the run directory and writes the resolved config into it.
pub fn prepare_run_dir(dir: &Path, cfg: &SimConfig) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let text = toml::to_string_pretty(cfg).context("serializing config")?;
    let tmp = dir.join("config.toml.tmp");
    std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, dir.join("config.toml")).context("renaming config.toml")?;
    Ok(())
}

impl RolloutArgs {
    /// The presets of the rollout: with a checkpoint, those not given as flags are the
    /// checkpoint's.
    pub(crate) fn layers(&self) -> anyhow::Result<spec::Layers> {
        match &self.ckpt {
            Some(path) => self.config.for_checkpoint(&path.with_extension("")),
            None => Ok(self.config.layers()),
        }
    }

    /// Where the rollout writes (`--out`, or `runs/<kind>-<task>-<seed>`).
    pub(crate) fn out_dir(&self, kind: &str) -> anyhow::Result<PathBuf> {
        Ok(match &self.out {
            Some(out) => out.clone(),
            None => PathBuf::from(format!("runs/{kind}-{}-{}", self.layers()?.task, self.seed)),
        })
    }
}

/// A callback that sees the env batch after each control step.
pub type StepHook<'a> = dyn FnMut(usize, &VecEnv) + 'a;

/// Runs the rollout; `on_step` (if any) sees the env batch after every control step.
pub fn rollout(args: &RolloutArgs, mut on_step: Option<&mut StepHook<'_>>) -> anyhow::Result<VecEnv> {
    let layers = args.layers()?;
    let cfg = layers.resolve()?;
    let dir = args.out_dir("rollout")?;
    prepare_run_dir(&dir, &cfg)?;
    let mut venv = VecEnv::new(cfg, args.envs, args.seed, 0, args.threads)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed ^ 0xAC710);
    let mut trace = std::io::BufWriter::new(std::fs::File::create(dir.join("trace.jsonl"))?);
    let mut episodes = std::io::BufWriter::new(std::fs::File::create(dir.join("episodes.jsonl"))?);
    let mut actions = vec![0.0f32; args.envs * ACT_DIM];
    let mut driver = match &args.ckpt {
        Some(path) => Some(actor::CheckpointDriver::load(path, &layers.sim_identity(), args.envs)?),
        None => None,
    };
    for t in 0..args.steps {
        if let Some(d) = driver.as_mut() {
            actions = d.act(&venv.observations())?;
        } else if let PolicyKind::Random = args.policy {
            actions.iter_mut().for_each(|a| *a = rng.random_range(-1.0..1.0));
        }
        let out = venv.step(&actions);
        if let Some(d) = driver.as_mut() {
            let ended: Vec<bool> = (0..args.envs).map(|i| out.terminated[i] || out.truncated[i]).collect();
            d.after_step(&actions, &ended);
        }
        for (i, env) in venv.envs().iter().enumerate() {
            let p = env.world().base_pose();
            let line = serde_json::json!({
                "t": t, "env": i, "base_pos": p.translation.to_array(), "base_quat_xyzw": p.rotation.to_array(),
                "command": env.command(), "reward": out.rewards[i],
                "terminated": out.terminated[i], "truncated": out.truncated[i], "obs": &env.obs()[..],
            });
            writeln!(trace, "{line}")?;
        }
        for (i, ep) in &out.episodes {
            let terms: Vec<String> = ep.terms.iter().map(|(n, v)| format!("{n}={v:.3}")).collect();
            println!(
                "env {i} episode: length {} ({:.2} s) reason {:?} return {:.3} | {}",
                ep.length,
                ep.length as f32 * venv.config().control_dt_s(),
                ep.reason,
                ep.total_reward,
                terms.join(" ")
            );
            writeln!(
                episodes,
                "{}",
                serde_json::json!({ "env": i, "step": t, "episode": ep })
            )?;
        }
        if let Some(f) = on_step.as_mut() {
            f(t, &venv);
        }
    }
    trace.flush()?;
    episodes.flush()?;
    println!(
        "diverged episodes: {}; trace and episodes in {}",
        venv.n_diverged(),
        dir.display()
    );
    Ok(venv)
}
