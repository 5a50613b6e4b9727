//! `dynamite bench-bus`: the bus overhead, measured. Runs the same work as `dynamite train` (one
//! process: 512 envs on 2 simulation threads, update in-process) and as `dynamite up` with actor
//! processes over zenoh (the envs split between them, one simulation thread each, no evaluator),
//! the latter both on plain TCP (`--insecure`) and on the secure bus (TLS with client
//! certificates and access control), alternating the two `--rounds` times because this
//! machine's speed drifts. It prints training env steps/s of each, their ratios, the weights
//! broadcast latency each actor reported, and the learner's chunk ingest rate.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::Context;
use learner::metrics::IterationMetrics;

/// Arguments of `dynamite bench-bus`.
#[derive(Debug, clap::Args)]
pub struct BenchBusArgs {
    /// PPO iterations of each run.
    #[arg(long, default_value_t = 12)]
    iterations: u64,
    /// Iterations left out of the means (start-up).
    #[arg(long, default_value_t = 2)]
    warmup: u64,
    /// Actor processes of the distributed run.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
    /// Times the plain and the secure bus runs alternate.
    #[arg(long, default_value_t = 2)]
    rounds: usize,
}

fn lines(path: &Path) -> anyhow::Result<Vec<IterationMetrics>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect())
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn run_child(args: &[String]) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let status = Command::new(exe).args(args).status()?;
    if !status.success() {
        anyhow::bail!("`dynamite {}` failed: {status}", args.join(" "));
    }
    Ok(())
}

/// The figures of one run, means over the iterations after warm-up.
struct Figures {
    env_steps_per_s: f64,
    sim_s: f64,
    inference_s: f64,
    update_s: f64,
    waiting_s: f64,
    latency_ms: f64,
    ingest_mb_per_s: f64,
    chunks: f64,
    mb: f64,
}

fn figures(path: &Path, warmup: u64) -> anyhow::Result<Figures> {
    let v: Vec<IterationMetrics> = lines(path)?.into_iter().filter(|l| l.iteration > warmup).collect();
    let field = |f: &dyn Fn(&IterationMetrics) -> Option<f64>| mean(v.iter().filter_map(f));
    Ok(Figures {
        env_steps_per_s: field(&|l| Some(l.env_steps_per_s)),
        sim_s: field(&|l| Some(l.time_sim_s)),
        inference_s: field(&|l| Some(l.time_inference_s)),
        update_s: field(&|l| Some(l.time_update_s)),
        waiting_s: field(&|l| l.time_waiting_s),
        latency_ms: field(&|l| {
            l.bus
                .as_ref()
                .map(|b| b.actors.values().map(|a| a.weights_latency_ms).fold(0.0, f64::max))
        }),
        ingest_mb_per_s: field(&|l| l.ingest.as_ref().map(|i| i.mb_per_s)),
        chunks: field(&|l| l.ingest.as_ref().map(|i| i.messages as f64)),
        mb: field(&|l| l.ingest.as_ref().map(|i| i.bytes as f64 / 1e6)),
    })
}

/// Runs `dynamite up` on the plain or the secure bus and returns its figures.
fn up_run(args: &BenchBusArgs, budget: &[String], secure: bool, round: usize) -> anyhow::Result<Figures> {
    let run = format!("bench-bus-{}-{round}", if secure { "tls" } else { "tcp" });
    let _ = std::fs::remove_dir_all(args.runs_dir.join(&run));
    let mut a = vec![
        "up".to_string(),
        "--run".into(),
        run.clone(),
        "--actors".into(),
        args.actors.to_string(),
        "--no-evaluator".into(),
        "--minutes".into(),
        "600".into(),
        "--plain".into(),
        "--runs-dir".into(),
        args.runs_dir.display().to_string(),
    ];
    if !secure {
        a.push("--insecure".into());
    }
    a.extend(budget.iter().cloned());
    run_child(&a)?;
    figures(&args.runs_dir.join(&run).join("metrics.jsonl"), args.warmup)
}

impl Figures {
    /// What the bus adds to an iteration: the learner's wait beyond the slowest actor's
    /// simulation and inference (transfer of weights and chunks, through the router). Unlike
    /// env steps/s it does not move with the machine's speed, which drifts between runs.
    fn bus_s(&self) -> f64 {
        self.waiting_s - self.sim_s - self.inference_s
    }
}

fn print_up(label: &str, actors: usize, f: &Figures) {
    println!(
        "{label} ({actors} actors): {:>8.0} env steps/s | sim {:.3} s, inference {:.3} s (slowest actor), update {:.3} s, waiting {:.3} s, bus {:.1} ms | weights latency {:.2} ms (slowest actor) | ingest {:.0} MB/s, {:.1} chunks, {:.2} MB per iteration",
        f.env_steps_per_s,
        f.sim_s,
        f.inference_s,
        f.update_s,
        f.waiting_s,
        f.bus_s() * 1e3,
        f.latency_ms,
        f.ingest_mb_per_s,
        f.chunks,
        f.mb
    );
}

/// Runs every variant and prints the figures.
pub fn run(args: &BenchBusArgs) -> anyhow::Result<()> {
    let budget = [
        "--set".to_string(),
        format!("train.iterations={}", args.iterations),
        "--set".into(),
        "train.checkpoint_every=100000".into(),
    ];
    let single = args.runs_dir.join("bench-single");
    let _ = std::fs::remove_dir_all(&single);
    let mut a = vec!["train".to_string(), "--run".into(), "bench-single".into()];
    a.extend(budget.iter().cloned());
    run_child(&a)?;
    let one = figures(&single.join("metrics.jsonl"), args.warmup)?;
    let (mut tcp, mut tls) = (Vec::new(), Vec::new());
    for round in 0..args.rounds.max(1) {
        tcp.push(up_run(args, &budget, false, round)?);
        tls.push(up_run(args, &budget, true, round)?);
    }
    println!(
        "iterations {} (means over {} after warm-up), {} rounds of plain and secure bus runs, alternating",
        args.iterations,
        args.iterations - args.warmup,
        tcp.len()
    );
    println!(
        "dynamite train (1 process): {:>8.0} env steps/s | sim {:.3} s, inference {:.3} s, update {:.3} s per iteration",
        one.env_steps_per_s, one.sim_s, one.inference_s, one.update_s
    );
    for (round, (a, b)) in tcp.iter().zip(&tls).enumerate() {
        print_up(&format!("round {round} up, plain TCP"), args.actors, a);
        print_up(&format!("round {round} up, TLS + access control"), args.actors, b);
    }
    let rate = |v: &[Figures]| mean(v.iter().map(|f| f.env_steps_per_s));
    let (r_tcp, r_tls) = (rate(&tcp), rate(&tls));
    println!(
        "ratio (plain TCP bus / single process): {:.3}",
        r_tcp / one.env_steps_per_s
    );
    println!("ratio (secure bus / plain TCP bus): {:.3}", r_tls / r_tcp);
    let bus = |v: &[Figures]| mean(v.iter().map(Figures::bus_s)) * 1e3;
    println!(
        "bus time per iteration (learner waiting beyond the actors' simulation and inference): plain TCP {:.1} ms, secure {:.1} ms",
        bus(&tcp),
        bus(&tls)
    );
    Ok(())
}
