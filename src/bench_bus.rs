//! `dynamite bench-bus`: the bus overhead, measured. Runs the same work twice — `dynamite train`
//! (one process: 512 envs on 2 simulation threads, update in-process) and `dynamite up` with
//! actor processes over zenoh (the envs split between them, one simulation thread each, no
//! evaluator) — and prints training env steps/s of both, their ratio, the weights broadcast
//! latency each actor reported, and the learner's chunk ingest rate.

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

/// Runs both and prints the figures.
pub fn run(args: &BenchBusArgs) -> anyhow::Result<()> {
    let it = args.iterations.to_string();
    let budget = [
        "--set".to_string(),
        format!("train.iterations={it}"),
        "--set".into(),
        "train.checkpoint_every=100000".into(),
    ];
    let single = args.runs_dir.join("bench-single");
    let _ = std::fs::remove_dir_all(&single);
    let mut a = vec!["train".to_string(), "--run".into(), "bench-single".into()];
    a.extend(budget.iter().cloned());
    run_child(&a)?;
    let _ = std::fs::remove_dir_all(args.runs_dir.join("bench-bus"));
    let mut a = vec![
        "up".to_string(),
        "--run".into(),
        "bench-bus".into(),
        "--actors".into(),
        args.actors.to_string(),
        "--no-evaluator".into(),
        "--minutes".into(),
        "600".into(),
        "--plain".into(),
        "--runs-dir".into(),
        args.runs_dir.display().to_string(),
    ];
    a.extend(budget.iter().cloned());
    run_child(&a)?;
    let keep = |l: &&IterationMetrics| l.iteration > args.warmup;
    let one = lines(&single.join("metrics.jsonl"))?;
    let bus = lines(&args.runs_dir.join("bench-bus").join("metrics.jsonl"))?;
    let rate = |v: &[IterationMetrics]| mean(v.iter().filter(keep).map(|l| l.env_steps_per_s));
    let field = |v: &[IterationMetrics], f: &dyn Fn(&IterationMetrics) -> Option<f64>| {
        mean(v.iter().filter(keep).filter_map(f))
    };
    let (r1, r2) = (rate(&one), rate(&bus));
    println!(
        "iterations {} (means over {} after warm-up)",
        args.iterations,
        args.iterations - args.warmup
    );
    println!(
        "dynamite train (1 process):        {r1:>8.0} env steps/s | sim {:.3} s, inference {:.3} s, update {:.3} s per iteration",
        field(&one, &|l| Some(l.time_sim_s)),
        field(&one, &|l| Some(l.time_inference_s)),
        field(&one, &|l| Some(l.time_update_s)),
    );
    println!(
        "dynamite up ({} actors over zenoh): {r2:>8.0} env steps/s | sim {:.3} s, inference {:.3} s (slowest actor), update {:.3} s, waiting {:.3} s",
        args.actors,
        field(&bus, &|l| Some(l.time_sim_s)),
        field(&bus, &|l| Some(l.time_inference_s)),
        field(&bus, &|l| Some(l.time_update_s)),
        field(&bus, &|l| l.time_waiting_s),
    );
    println!("ratio (bus / single process): {:.3}", r2 / r1);
    let latency = field(&bus, &|l| {
        l.bus
            .as_ref()
            .map(|b| b.actors.values().map(|a| a.weights_latency_ms).fold(0.0, f64::max))
    });
    println!(
        "weights broadcast latency (publication to acting, slowest of {} actors): {latency:.2} ms",
        args.actors
    );
    println!(
        "chunk ingest (decode + validate): {:.0} MB/s, {:.1} chunks and {:.2} MB per iteration",
        field(&bus, &|l| l.ingest.as_ref().map(|i| i.mb_per_s)),
        field(&bus, &|l| l.ingest.as_ref().map(|i| i.messages as f64)),
        field(&bus, &|l| l.ingest.as_ref().map(|i| i.bytes as f64 / 1e6)),
    );
    Ok(())
}
