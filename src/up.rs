//! `dynamite up`: a whole experiment on this machine — an embedded zenoh router, the learner,
//! actor processes and the evaluator, each its own process of this binary on loopback — with a
//! live view, a complete run directory, and a clean shutdown on Ctrl-C (the learner writes a
//! final checkpoint, the evaluator finishes, then the router stops).
//!
//! `up` supervises its children: a service that exits before the run is over is started again
//! after a backoff (1 s, doubling to 30 s), at most `--max-restarts` times each, as RLlib
//! restarts failed env runners. A crashed learner restarts from its newest checkpoint
//! (`--resume`), and the actors and the evaluator it told to stop start again with it. Every
//! restart is printed and shown in the live view. The time budget is `up`'s: a restarted
//! learner is stopped when it is spent.
//!
//! The bus is secure unless `--insecure` is given: `up` makes the run's credentials in
//! `runs/<run>/bus/` (a new authority, a certificate per role), the router listens on loopback
//! with TLS, client certificates required and zenoh's access control (`bus::secure`), and each
//! service presents its role's certificate.

use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::config::ConfigArgs;
use crate::net::BusArgs;
use crate::watch::LiveView;

mod defaults;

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
    /// How many times each service is restarted after it exits before the run is over.
    #[arg(long, default_value_t = 5)]
    max_restarts: u32,
    /// Plain TCP with no access control instead of the secure bus (anyone who can reach the
    /// loopback port can then read and write the run).
    #[arg(long)]
    insecure: bool,
}

/// What a child service does in the run (how it is restarted and when it is done).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Role {
    Router,
    Learner,
    Actor,
    Evaluator,
}

/// A child service: how it was started, its process, and its restarts.
struct Service {
    name: String,
    role: Role,
    args: Vec<String>,
    child: Child,
    /// Times it was started again.
    restarts: u32,
    /// When its exited process is due to start again.
    restart_at: Option<Instant>,
    /// It exited successfully: its part of the run is over (an actor or the evaluator told by
    /// the learner that the run finished).
    done: bool,
}

/// The first wait before a restart; each further restart of the same service doubles it.
const FIRST_BACKOFF: Duration = Duration::from_secs(1);
/// The longest wait before a restart.
const MAX_BACKOFF: Duration = Duration::from_secs(30);

/// The wait before restart number `n` (1-based) of a service.
fn backoff(n: u32) -> Duration {
    FIRST_BACKOFF
        .saturating_mul(1 << n.saturating_sub(1).min(5))
        .min(MAX_BACKOFF)
}

/// Starts `dynamite <args>` with stdout copied to `logs/<name>.log` and to the returned channel
/// (stderr goes to the log).
fn start_process(
    name: &str,
    args: &[String],
    logs: &Path,
) -> anyhow::Result<(Child, std::sync::mpsc::Receiver<String>)> {
    let exe = std::env::current_exe().context("locating the dynamite binary")?;
    let path = logs.join(format!("{name}.log"));
    // Appending: a restarted service's log follows the one of the process it replaces.
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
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
    println!("up: started {name} (pid {})", child.id());
    Ok((child, rx))
}

fn spawn(
    name: &str,
    role: Role,
    args: &[String],
    logs: &Path,
) -> anyhow::Result<(Service, std::sync::mpsc::Receiver<String>)> {
    let (child, rx) = start_process(name, args, logs)?;
    let service = Service {
        name: name.to_string(),
        role,
        args: args.to_vec(),
        child,
        restarts: 0,
        restart_at: None,
        done: false,
    };
    Ok((service, rx))
}

impl Service {
    /// Starts the service again with its arguments and `extra`.
    fn restart(&mut self, logs: &Path, extra: &[String]) -> anyhow::Result<()> {
        let args = [self.args.as_slice(), extra].concat();
        (self.child, _) = start_process(&self.name, &args, logs)?;
        self.restarts += 1;
        self.restart_at = None;
        self.done = false;
        Ok(())
    }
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
        c.task().into(),
        "--gains".into(),
        c.gains().into(),
        "--rewards".into(),
        c.rewards().into(),
        "--model".into(),
        c.model().into(),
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
    let mut config = defaults::with_up_defaults(&args.config)?;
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
    let secure = if args.insecure {
        None
    } else {
        let creds = bus::secure::Credentials::generate(&dir.join("bus"), &[])?;
        Some(creds.dir().to_path_buf())
    };
    let endpoint = format!("{}/127.0.0.1:{port}", if secure.is_some() { "tls" } else { "tcp" });
    let secure_flag: Vec<String> = match &secure {
        Some(d) => vec!["--secure".into(), d.display().to_string()],
        None => Vec::new(),
    };
    let common = |role: &str| -> Vec<String> {
        let mut v: Vec<String> = vec![
            "--tensor-threads".into(),
            "1".into(),
            role.into(),
            "--run".into(),
            args.run.clone(),
            "--connect".into(),
            endpoint.clone(),
        ];
        v.extend(secure_flag.iter().cloned());
        v
    };
    let runs_dir = args.runs_dir.display().to_string();
    let mut services: Vec<Service> = Vec::new();
    let result = (|| -> anyhow::Result<()> {
        let (mut router, rx) = spawn(
            "router",
            Role::Router,
            &[
                vec!["router".into(), "--listen".into(), endpoint.clone()],
                secure_flag.clone(),
            ]
            .concat(),
            &logs,
        )?;
        wait_ready(&mut router, &rx, Duration::from_secs(30), stop)?;
        services.push(router);
        let mut learner_args = common("learner");
        learner_args.extend(["--runs-dir".into(), runs_dir.clone()]);
        learner_args.extend(config_flags(&config));
        let (mut learner, rx) = spawn("learner", Role::Learner, &learner_args, &logs)?;
        wait_ready(&mut learner, &rx, Duration::from_secs(120), stop)?;
        services.push(learner);
        for i in 0..args.actors {
            let mut a = common("actor");
            a.extend(["--index".into(), i.to_string()]);
            let (s, rx) = spawn(&format!("actor{i}"), Role::Actor, &a, &logs)?;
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
            let (s, rx) = spawn("evaluator", Role::Evaluator, &e, &logs)?;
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
        let supervisor = Supervisor {
            logs: logs.clone(),
            ckpt_dir: dir.join("ckpt"),
            max_restarts: args.max_restarts,
            // The learner keeps the same budget itself; this only cuts a restarted one short.
            deadline: Instant::now() + Duration::from_secs_f64(args.minutes * 60.0 + 5.0),
        };
        let watch = BusArgs::client(&args.run, &endpoint, secure.clone());
        follow(args, &watch, &mut services, &supervisor, stop)
    })();
    shutdown(&mut services);
    result?;
    println!("run directory: {}", dir.display());
    if let Ok(text) = std::fs::read_to_string(dir.join("eval").join("eval.jsonl"))
        && let Some(last) = text.lines().last()
    {
        println!("last evaluation: {last}");
    }
    if let Ok(Some(stem)) = learner::latest_checkpoint(&dir.join("ckpt")) {
        println!(
            "take the policy out of the project (ONNX, deploy spec, the robot as MJCF): dynamite export --ckpt {} \
             --out {} --mjcf",
            stem.display(),
            dir.join("export").display()
        );
    }
    Ok(())
}

/// What supervising the services needs to know.
struct Supervisor {
    logs: PathBuf,
    /// The run's checkpoints, which a restarted learner resumes from.
    ckpt_dir: PathBuf,
    max_restarts: u32,
    /// When the run's time budget is spent.
    deadline: Instant,
}

impl Supervisor {
    /// Notices services that exited, restarts those whose backoff has passed, and says whether
    /// the learner finished the run.
    fn check(&self, services: &mut [Service], view: &mut LiveView) -> anyhow::Result<bool> {
        let now = Instant::now();
        let mut learner_restarted = false;
        for s in services.iter_mut() {
            if s.restart_at.is_none()
                && !s.done
                && let Some(status) = s.child.try_wait()?
            {
                if status.success() && s.role == Role::Learner {
                    return Ok(true);
                }
                if status.success() && matches!(s.role, Role::Actor | Role::Evaluator) {
                    s.done = true;
                    continue;
                }
                if s.restarts >= self.max_restarts {
                    anyhow::bail!(
                        "{} exited with {status} after {} restarts: giving up (see {})",
                        s.name,
                        s.restarts,
                        self.logs.join(format!("{}.log", s.name)).display()
                    );
                }
                let wait = backoff(s.restarts + 1);
                println!(
                    "up: {} exited with {status}; restarting it in {:.0} s (restart {} of at most {})",
                    s.name,
                    wait.as_secs_f64(),
                    s.restarts + 1,
                    self.max_restarts
                );
                s.restart_at = Some(now + wait);
            }
            if s.restart_at.is_some_and(|at| now >= at) {
                self.restart(s, view)?;
                learner_restarted |= s.role == Role::Learner;
            }
        }
        if learner_restarted {
            // A learner that stopped on an error told the actors and the evaluator that the run
            // was over: they start again with it.
            for s in services.iter_mut().filter(|s| s.done) {
                self.restart(s, view)?;
            }
        }
        Ok(false)
    }

    fn restart(&self, s: &mut Service, view: &mut LiveView) -> anyhow::Result<()> {
        let resume = s.role == Role::Learner && learner::latest_checkpoint(&self.ckpt_dir)?.is_some();
        let extra = if resume {
            vec!["--resume".to_string()]
        } else {
            Vec::new()
        };
        s.restart(&self.logs, &extra)?;
        view.restarts.insert(s.name.clone(), s.restarts);
        println!(
            "up: restarted {} (restart {}){}",
            s.name,
            s.restarts,
            if resume { ", from its newest checkpoint" } else { "" }
        );
        Ok(())
    }
}

/// Shows the live view and supervises the services until the learner finishes or Ctrl-C.
fn follow(
    args: &UpArgs,
    watch: &BusArgs,
    services: &mut [Service],
    supervisor: &Supervisor,
    stop: &bus::Shutdown,
) -> anyhow::Result<()> {
    let keys = watch.keys()?;
    let bus = watch.open(bus::secure::Role::Watch)?;
    let metrics = bus.subscribe(&keys.metrics_all(), 1024)?;
    let heartbeats = bus.subscribe(&keys.heartbeat_all(), 1024)?;
    let plain = args.plain || !std::io::stdout().is_terminal();
    let mut view = LiveView::default();
    let (mut last_draw, mut last_iteration) = (Instant::now(), 0u64);
    let mut budget_spent = false;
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
        if stop.requested() {
            println!("stopping: waiting for the learner's final checkpoint");
            return Ok(());
        }
        if supervisor.check(services, &mut view)? {
            println!("{}", view.render(&args.run));
            return Ok(());
        }
        if !budget_spent && Instant::now() > supervisor.deadline {
            budget_spent = true;
            println!("up: the time budget is spent: asking the learner for its final checkpoint");
            for s in services.iter().filter(|s| s.role == Role::Learner) {
                interrupt(s);
            }
        }
    }
}

/// Stops every service: learner first (final checkpoint), then evaluator and actors, then the
/// router.
fn shutdown(services: &mut [Service]) {
    let order = |role: Role| match role {
        Role::Learner => 0,
        Role::Router => 2,
        Role::Actor | Role::Evaluator => 1,
    };
    for rank in 0..3 {
        for s in services.iter_mut().filter(|s| order(s.role) == rank) {
            if let Ok(None) = s.child.try_wait() {
                interrupt(s);
            }
        }
        for s in services.iter_mut().filter(|s| order(s.role) == rank) {
            wait_exit(s, Duration::from_secs(if rank == 0 { 120 } else { 60 }));
        }
    }
}
