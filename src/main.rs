//! `dynamite`: the command-line entry point. Subcommands are thin: they resolve the
//! configuration, then call into the library crates.

mod actor_svc;
mod bench_bus;
mod bench_policy;
mod config;
mod credentials;
mod eval;
mod evaluator_svc;
mod export;
mod learner_svc;
mod net;
mod render;
mod report;
mod router;
mod sim_cmd;
mod sim_rollout;
mod study;
mod train;
mod up;
mod watch;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// mimalloc keeps freed pages for reuse: with glibc's allocator a third of a candle update went
/// to page faults on freshly mapped tensor buffers.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Distributed CPU actor-learner for humanoid locomotion RL (Unitree G1 in rapier3d).
#[derive(Debug, Parser)]
#[command(name = "dynamite", version)]
struct Cli {
    /// Threads for each of candle's kernels, matrix products included (the simulation has its
    /// own `--threads` / `train.sim_threads`; the learner computes `ppo.grad_shards` shards of
    /// a minibatch on threads of their own). One is fastest: candle's spinning pools and the
    /// matrix-multiply threads cost more in wake-ups than they gain at these sizes.
    #[arg(long, global = true, default_value_t = 1)]
    tensor_threads: usize,
    #[command(subcommand)]
    command: Command,
}

/// Sets candle's thread count, which candle reads only from the environment.
#[allow(unsafe_code)]
fn set_tensor_threads(n: usize) {
    // SAFETY: called first thing in `main`, before this process starts any other thread, so no
    // concurrent reader of the environment exists.
    unsafe {
        std::env::set_var("CANDLE_NUM_THREADS", n.max(1).to_string());
        // candle's matrix products take their thread count from rayon's variable (the
        // simulation's pool is built with an explicit size and does not read it).
        std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string());
    }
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
    /// A checkpoint's policy as ONNX (normalizer folded in) with its deployment spec.
    Export(export::ExportArgs),
    /// Policy inference and PPO minibatch timings per model.
    BenchPolicy(bench_policy::BenchPolicyArgs),
    /// A whole experiment on this machine: router, learner, actors and evaluator processes.
    /// Trains with `up`'s own defaults (256 envs, KL target 0.02, entropy 0.005) unless
    /// `--set` or `--config` gives those keys.
    Up(up::UpArgs),
    /// A zenoh router for the run's services.
    Router(router::RouterArgs),
    /// A run's certificate authority and a certificate per role, for a secure bus.
    Credentials(credentials::CredentialsArgs),
    /// The learner service: PPO + aux updates on chunks from the bus, weights, checkpoints.
    Learner(learner_svc::LearnerArgs),
    /// An actor service: a batch of envs acting with the latest weights, publishing chunks.
    Actor(actor_svc::ActorArgs),
    /// The evaluator service: evaluates each announced checkpoint.
    Evaluator(evaluator_svc::EvaluatorArgs),
    /// A live view of a run's metrics.
    Watch(watch::WatchArgs),
    /// Bus overhead: `train` in one process vs `up` with actor processes, same work.
    BenchBus(bench_bus::BenchBusArgs),
    /// Aggregates suite results of models x seeds into tables and paired tests.
    Report(report::ReportArgs),
    /// Train and evaluate a study grid (models x seeds x tasks), resumable, then write its report.
    Study(study::StudyArgs),
}

/// Whether the user set mimalloc's purge delay in the environment (under its name or its old one).
fn purge_delay_set_by_user() -> bool {
    ["MIMALLOC_PURGE_DELAY", "MIMALLOC_RESET_DELAY"]
        .iter()
        .any(|name| std::env::var_os(name).is_some())
}

/// mimalloc's `mi_option_purge_delay` (`mimalloc.h`, the same index in its v2 and v3; the sys
/// crate names the options around it but not this one).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps mimalloc from returning freed pages to the OS: a candle update frees and re-allocates
/// the same large buffers every minibatch, and re-faulting them (the kernel zeroes each page) cost
/// a tenth to a fifth of an update. Set through mimalloc's API, not its environment variable:
/// mimalloc 3 reads its options when it starts, before `main`, so a variable set here would be
/// ignored (it was, from the mimalloc 3 upgrade on: 368 purges in an LSTM benchmark). An explicit
/// `MIMALLOC_PURGE_DELAY` (or its old name `MIMALLOC_RESET_DELAY`) is kept.
#[allow(unsafe_code)]
fn keep_freed_pages() {
    if !purge_delay_set_by_user() {
        // SAFETY: first thing in `main`, before this process starts any other thread (mimalloc 3
        // writes the option without synchronization).
        unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    }
}

fn main() -> ExitCode {
    keep_freed_pages();
    // Before any thread starts, so that every thread inherits it.
    policy::ops::flush_subnormals_to_zero();
    let cli = Cli::parse();
    set_tensor_threads(cli.tensor_threads);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let shutdown = bus::Shutdown::new();
    if matches!(
        cli.command,
        Command::Up(_)
            | Command::Router(_)
            | Command::Learner(_)
            | Command::Actor(_)
            | Command::Evaluator(_)
            | Command::Watch(_)
    ) {
        net::install_stop_handler(&shutdown);
    }
    let res = match cli.command {
        Command::Sim(cmd) => sim_cmd::run(cmd),
        Command::Train(args) => train::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Export(args) => export::run(&args),
        Command::BenchPolicy(args) => bench_policy::run(&args),
        Command::Up(args) => up::run(&args, &shutdown),
        Command::Router(args) => router::run(&args, &shutdown),
        Command::Credentials(args) => credentials::run(&args),
        Command::Learner(args) => learner_svc::run(&args, &shutdown),
        Command::Actor(args) => actor_svc::run(&args, &shutdown),
        Command::Evaluator(args) => evaluator_svc::run(&args, &shutdown),
        Command::Watch(args) => watch::run(&args, &shutdown),
        Command::BenchBus(args) => bench_bus::run(&args),
        Command::Report(args) => report::run(&args),
        Command::Study(args) => study::run(&args),
    };
    match res {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[allow(unsafe_code)]
    fn freed_pages_are_kept_after_startup() {
        // The index is the one before `mi_option_use_numa_nodes`, as in mimalloc.h.
        assert_eq!(
            super::MI_OPTION_PURGE_DELAY + 1,
            libmimalloc_sys::mi_option_use_numa_nodes
        );
        if !super::purge_delay_set_by_user() {
            super::keep_freed_pages();
            // SAFETY: reading an option.
            assert_eq!(
                unsafe { libmimalloc_sys::mi_option_get(super::MI_OPTION_PURGE_DELAY) },
                -1
            );
        }
    }
}
