//! `dynamite`: the command-line entry point. Subcommands are thin: they resolve the
//! configuration, then call into the library crates.

mod agent;
mod config;
mod eval;
mod render;
mod sim_cmd;
mod train;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Distributed CPU actor-learner for humanoid locomotion RL (Unitree G1 in rapier3d).
#[derive(Debug, Parser)]
#[command(name = "dynamite", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Simulation tools: rollouts, rendering, benchmarks.
    #[command(subcommand)]
    Sim(sim_cmd::SimCommand),
    /// Single-process PPO training (env batch + policy + update, no bus).
    Train(train::TrainArgs),
    /// In-distribution evaluation of a checkpoint (the walking criterion).
    Eval(eval::EvalArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let res = match cli.command {
        Command::Sim(cmd) => sim_cmd::run(cmd),
        Command::Train(args) => train::run(&args),
        Command::Eval(args) => eval::run(&args),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
