//! `dynamite up`: a whole experiment on this machine — an embedded zenoh router, the learner,
//! actor processes and the evaluator, each its own process of this binary on loopback — with a
//! live view, a complete run directory, and a clean shutdown on Ctrl-C (the learner writes a
//! final checkpoint, the evaluator finishes, then the router stops).

use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::ConfigArgs;
use crate::net::BusArgs;
use crate::watch::LiveView;

/// Arguments of `dynamite up`.
#[derive(Debug, clap::Args)]
pub struct UpArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run id (`runs/<run>`).
    #[arg(long, default_value = "up")]
    run: String,
    /// Actor processes (the run's `ppo.n_envs` envs are split evenly between them).
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Training budget in minutes.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// Do not start the evaluator.
    #[arg(long)]
    no_evaluator: bool,
    /// A suite the evaluator runs on the final checkpoint besides the in-distribution
    /// evaluation of every checkpoint (`id`: none).
    #[arg(long, default_value = "id", value_parser = ["id", "sweeps", "push", "all", "representation"])]
    eval_suite: String,
    /// Episodes per level of `--eval-suite`.
    #[arg(long, default_value_t = 10)]
    eval_suite_episodes: usize,
    /// Router port on 127.0.0.1 (0: any free port).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// One line per iteration instead of the redrawn view (the default when stdout is not a
    /// terminal).
    #[arg(long)]
    plain: bool,
    /// Directory holding run directories.
    #[arg(long, default_value = "runs")]
    runs_dir: PathBuf,
}

/// A child service with its log file.
struct Service {
    name: String,
    child: Child,
}

fn spawn(name: &str, args: &[String], logs: &Path) -> anyhow::Result<(Service, std::sync::mpsc::Receiver<String>)> {
    let exe = std::env::current_exe().context("locating the dynamite binary")?;
    let log = std::fs::File::create(logs.join(format!("{name}.log")))?;
    let mut child = Command::new(exe)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log.try_clone()?))
        .spawn()
        .with_context(|| format!("starting {name}"))?;
    let stdout = child.stdout.take().context("child stdout")?;
    let (tx, rx) = std::sync::mpsc::channel();
    let mut log = log;
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let _ = writeln!(log, "{line}");
            let _ = tx.send(line);
        }
    });
    Ok((
        Service {
            name: name.to_string(),
            child,
        },
        rx,
    ))
}

fn wait_ready(
    service: &mut Service,
    lines: &std::sync::mpsc::Receiver<String>,
    patience: Duration,
    stop: &bus::Shutdown,
) -> anyhow::Result<()> {
    let start = Instant::now();
    while start.elapsed() < patience {
        if let Ok(line) = lines.recv_timeout(Duration::from_millis(100))
            && line.starts_with("ready ")
        {
            return Ok(());
        }
        if let Some(status) = service.child.try_wait()? {
            anyhow::bail!(
                "{} exited with {status} before it was ready (see its log)",
                service.name
            );
        }
        if stop.requested() {
            anyhow::bail!("stopped");
        }
    }
    anyhow::bail!("{} not ready after {:.0} s", service.name, patience.as_secs_f64())
}

/// Asks a child to stop cleanly (SIGINT, as Ctrl-C in a terminal would).
fn interrupt(service: &Service) {
    let _ = Command::new("kill")
        .args(["-INT", &service.child.id().to_string()])
        .status();
}

fn wait_exit(service: &mut Service, patience: Duration) {
    let start = Instant::now();
    while start.elapsed() < patience {
        if let Ok(Some(_)) = service.child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    tracing::warn!(
        "{} did not stop in {:.0} s: killing it",
        service.name,
        patience.as_secs_f64()
    );
    let _ = service.child.kill();
    let _ = service.child.wait();
}

fn config_flags(c: &ConfigArgs) -> Vec<String> {
    let mut v = vec![
        "--task".into(),
        c.task.clone(),
        "--gains".into(),
        c.gains.clone(),
        "--rewards".into(),
        c.rewards.clone(),
        "--model".into(),
        c.model.clone(),
    ];
    if let Some(p) = &c.config {
        v.extend(["--config".into(), p.display().to_string()]);
    }
    for o in &c.overrides {
        v.extend(["--set".into(), o.clone()]);
    }
    v
}

/// Runs the experiment.
pub fn run(args: &UpArgs, stop: &bus::Shutdown) -> anyhow::Result<()> {
    if args.actors == 0 {
        anyhow::bail!("--actors must be >= 1");
    }
    let mut config = args.config.clone();
    let base = config.resolve_run()?;
    let n_envs = base.ppo.n_envs;
    if n_envs % args.actors != 0 {
        anyhow::bail!(
            "`ppo.n_envs` = {n_envs} does not split evenly over {} actors: pick --actors from the divisors of {n_envs}",
            args.actors
        );
    }
    config.overrides.extend([
        format!("dist.actor_envs={}", n_envs / args.actors),
        format!("train.minutes={}", args.minutes),
        "train.sim_threads=1".into(),
    ]);
    config.resolve_run()?;
    let dir = spec::run_dir(&args.runs_dir, &args.run)?;
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    let port = if args.port == 0 {
        bus::free_local_port()?
    } else {
        args.port
    };
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let common = |role: &str| -> Vec<String> {
        vec![
            "--tensor-threads".into(),
            "1".into(),
            role.into(),
            "--run".into(),
            args.run.clone(),
            "--connect".into(),
            endpoint.clone(),
        ]
    };
    let runs_dir = args.runs_dir.display().to_string();
    let mut services: Vec<Service> = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        let (mut router, rx) = spawn("router", &["router".into(), "--listen".into(), endpoint.clone()], &logs)?;
        wait_ready(&mut router, &rx, Duration::from_secs(30), stop)?;
        services.push(router);
        let mut learner_args = common("learner");
        learner_args.extend(["--runs-dir".into(), runs_dir.clone()]);
        learner_args.extend(config_flags(&config));
        let (mut learner, rx) = spawn("learner", &learner_args, &logs)?;
        wait_ready(&mut learner, &rx, Duration::from_secs(120), stop)?;
        services.push(learner);
        for i in 0..args.actors {
            let mut a = common("actor");
            a.extend(["--index".into(), i.to_string()]);
            let (s, rx) = spawn(&format!("actor{i}"), &a, &logs)?;
            services.push(s);
            let k = services.len() - 1;
            wait_ready(&mut services[k], &rx, Duration::from_secs(120), stop)?;
        }
        if !args.no_evaluator {
            let mut e = common("evaluator");
            e.extend(["--runs-dir".into(), runs_dir.clone()]);
            e.extend([
                "--suite".into(),
                args.eval_suite.clone(),
                "--suite-episodes".into(),
                args.eval_suite_episodes.to_string(),
            ]);
            let (s, rx) = spawn("evaluator", &e, &logs)?;
            services.push(s);
            let k = services.len() - 1;
            wait_ready(&mut services[k], &rx, Duration::from_secs(120), stop)?;
        }
        println!(
            "up: router {endpoint}, learner, {} actors{}; logs in {}",
            args.actors,
            if args.no_evaluator { "" } else { ", evaluator" },
            logs.display()
        );
        follow(args, &endpoint, &mut services, stop)
    })();
    shutdown(&mut services);
    result?;
    println!("run directory: {}", dir.display());
    if let Ok(text) = std::fs::read_to_string(dir.join("eval").join("eval.jsonl"))
        && let Some(last) = text.lines().last()
    {
        println!("last evaluation: {last}");
    }
    Ok(())
}

/// Shows the live view until the learner exits or Ctrl-C.
fn follow(args: &UpArgs, endpoint: &str, services: &mut [Service], stop: &bus::Shutdown) -> anyhow::Result<()> {
    let bus_args = BusArgs {
        run: args.run.clone(),
        connect: vec![endpoint.to_string()],
        listen: Vec::new(),
        mode: bus::Mode::Client,
        multicast: false,
        connect_timeout_s: 10.0,
    };
    let keys = bus_args.keys()?;
    let bus = bus_args.open()?;
    let metrics = bus.subscribe(&keys.metrics_all(), 1024)?;
    let heartbeats = bus.subscribe(&keys.heartbeat_all(), 1024)?;
    let plain = args.plain || !std::io::stdout().is_terminal();
    let mut view = LiveView::default();
    let (mut last_draw, mut last_iteration) = (Instant::now(), 0u64);
    loop {
        while let Some(m) = heartbeats.try_recv() {
            view.ingest(&m);
        }
        if let Some(m) = metrics.recv_timeout(Duration::from_millis(100)) {
            view.ingest(&m);
        }
        if plain {
            if view.iteration != last_iteration {
                println!("{}", view.line());
                last_iteration = view.iteration;
            }
        } else if last_draw.elapsed() > Duration::from_secs(1) {
            print!("\x1b[H\x1b[2J{}", view.render(&args.run));
            let _ = std::io::stdout().flush();
            last_draw = Instant::now();
        }
        let learner = services.iter_mut().find(|s| s.name == "learner");
        if let Some(l) = learner
            && l.child.try_wait()?.is_some()
        {
            println!("{}", view.render(&args.run));
            return Ok(());
        }
        if stop.requested() {
            println!("stopping: waiting for the learner's final checkpoint");
            return Ok(());
        }
    }
}

/// Stops every service: learner first (final checkpoint), then evaluator and actors, then the
/// router.
fn shutdown(services: &mut [Service]) {
    let order = |name: &str| match name {
        "learner" => 0,
        "router" => 2,
        _ => 1,
    };
    for rank in 0..3 {
        for s in services.iter_mut().filter(|s| order(&s.name) == rank) {
            if let Ok(None) = s.child.try_wait() {
                interrupt(s);
            }
        }
        for s in services.iter_mut().filter(|s| order(&s.name) == rank) {
            wait_exit(s, Duration::from_secs(if rank == 0 { 120 } else { 60 }));
        }
    }
}
