//! `dynamite sim …`: rollouts with a zero or random policy, rendering, and the sim benchmark.

use std::time::Instant;

use sim::{ACT_DIM, VecEnv};

use crate::config::ConfigArgs;
use crate::sim_rollout::{RolloutArgs, rollout};

/// The `sim` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Roll out envs with a zero or random policy; print episode summaries, write a JSONL trace.
    Rollout(RolloutArgs),
    /// Render a rollout as a GIF (side and front views) plus its last frame as PNG.
    Render(RenderArgs),
    /// Control steps per second for 1 and 64 envs, on 1 thread and on all.
    Bench(BenchArgs),
}

/// Arguments of `sim render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    #[command(flatten)]
    rollout: RolloutArgs,
    /// Draw every n-th control step.
    #[arg(long, default_value_t = 5)]
    every: usize,
}

/// Arguments of `sim bench`.
#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Control steps per measurement.
    #[arg(long, default_value_t = 200)]
    steps: usize,
}

/// Runs a `sim` subcommand.
pub fn run(cmd: SimCommand) -> anyhow::Result<()> {
    match cmd {
        SimCommand::Rollout(args) => rollout(&args, None).map(|_| ()),
        SimCommand::Render(args) => crate::render::render(&args.rollout, args.every),
        SimCommand::Bench(args) => bench(&args),
    }
}

fn bench(args: &BenchArgs) -> anyhow::Result<()> {
    let cfg = args.config.resolve()?;
    let all = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!(
        "sim bench: task {}, gains {}, dt {} s x {}, solver iterations {}, {} control steps per run",
        args.config.task(),
        cfg.actuation.preset,
        cfg.physics.dt_s,
        cfg.physics.decimation,
        cfg.physics.solver_iterations,
        args.steps
    );
    for n_envs in [1usize, 64] {
        for threads in [1usize, all] {
            let mut venv = VecEnv::new(cfg.clone(), n_envs, 0, 0, threads)?;
            let actions = vec![0.0f32; n_envs * ACT_DIM];
            for _ in 0..10 {
                venv.step(&actions);
            }
            let t0 = Instant::now();
            let mut resets = 0;
            for _ in 0..args.steps {
                resets += venv.step(&actions).episodes.len();
            }
            let secs = t0.elapsed().as_secs_f64();
            let steps = (n_envs * args.steps) as f64;
            println!(
                "envs {n_envs:>3} threads {threads}: {:>8.0} control steps/s ({:>8.0} physics steps/s, {:>6.1} us/physics step/core, {resets} resets)",
                steps / secs,
                steps * cfg.physics.decimation as f64 / secs,
                secs * 1e6 * threads as f64 / (steps * cfg.physics.decimation as f64)
            );
        }
    }
    Ok(())
}
