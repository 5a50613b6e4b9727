//! The distributed system end to end: real `dynamite` processes (router, learner, actors) on
//! loopback, observed through the bus like any other client. Each test waits on readiness lines
//! and on the learner's published metrics, never on fixed sleeps.
//!
//! - an actor killed with SIGKILL: training continues with the other, the loss is counted, and a
//!   restarted actor rejoins with the latest weights;
//! - the learner killed with SIGKILL and restarted with `--resume`: it continues from its last
//!   checkpoint's iteration, and the running actor follows it;
//! - the router killed and restarted: every service reconnects, the gap is counted, training
//!   goes on;
//! - 20,000 made-up actors' heartbeats: none is from a slot's holder, all are dropped and
//!   counted, the learner's state does not grow;
//! - a spare actor takes over the env columns of a killed one; a chunk for another actor's
//!   columns without its token is dropped and counted;
//! - a chunk with huge rewards from an admitted actor: refused as beyond the run's bounds; at the
//!   largest admitted rewards the updates stay finite or are skipped, and the next
//!   checkpoint loads;
//! - `up` with an actor and then the learner killed: it restarts both, the learner from its
//!   newest checkpoint;
//! - malformed bytes, wrong shapes, another run id, another configuration and an oversized
//!   message on the bus: each rejected and counted, nothing crashes, no sample is accepted;
//! - a secure run (credentials from `dynamite credentials`, TLS, access control): sessions
//!   without its certificates cannot join, and an actor's certificate can neither stop the run,
//!   replace its weights nor fetch its checkpoints.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use prost::Message;
use proto::{Metrics, RunSpec, Tensor, TrajectoryChunk};

const PATIENCE: Duration = Duration::from_secs(180);

/// A small, fast configuration: 2 actors x 4 envs x 8 steps per iteration.
const CONFIG: &[&str] = &[
    "--set",
    "ppo.n_envs=8",
    "--set",
    "ppo.rollout_len=8",
    "--set",
    "ppo.minibatches=2",
    "--set",
    "ppo.epochs=1",
    "--set",
    "train.checkpoint_every=2",
    "--set",
    "train.iterations=100000",
    "--set",
    "train.sim_threads=1",
    "--set",
    "dist.actor_envs=4",
    "--set",
    "dist.heartbeat_s=0.2",
    "--set",
    "dist.missed_heartbeats=10",
    "--set",
    "dist.iteration_timeout_s=30",
    "--set",
    "dist.resend_after_s=5",
    "--set",
    "dist.max_message_mib=1",
    "--set",
    "model.hidden=[64, 64]",
];

/// One service process; killed when dropped.
struct Proc {
    name: String,
    child: Child,
    lines: Receiver<String>,
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Proc {
    fn start(dir: &Path, name: &str, args: &[String]) -> Proc {
        Self::start_until(dir, name, args, "ready ")
    }

    /// Starts the process and waits for a stdout line starting with `prefix`.
    fn start_until(dir: &Path, name: &str, args: &[String], prefix: &str) -> Proc {
        let log = std::fs::File::create(dir.join(format!("{name}.log"))).expect("log file");
        let mut child = Command::new(env!("CARGO_BIN_EXE_dynamite"))
            .current_dir(dir)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log))
            .spawn()
            .expect("the binary starts");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut p = Proc {
            name: name.to_string(),
            child,
            lines: rx,
        };
        p.wait_line(prefix, dir);
        p
    }

    fn wait_line(&mut self, prefix: &str, dir: &Path) -> String {
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100))
                && line.starts_with(prefix)
            {
                return line;
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                let log = std::fs::read_to_string(dir.join(format!("{}.log", self.name))).unwrap_or_default();
                panic!("{} exited with {status} before `{prefix}`:\n{log}", self.name);
            }
        }
        panic!("{} printed no `{prefix}` line", self.name);
    }

    fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

/// A test's scratch directory, router port and process arguments.
struct Cluster {
    dir: PathBuf,
    endpoint: String,
    run: String,
    /// The run's credentials directory on a secure bus.
    secure: Option<PathBuf>,
}

impl Cluster {
    fn new(name: &str) -> Cluster {
        let dir = std::env::temp_dir().join(format!("dynamite-dist-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch dir");
        let port = bus::free_local_port().expect("a free port");
        Cluster {
            dir,
            endpoint: format!("tcp/127.0.0.1:{port}"),
            run: name.to_string(),
            secure: None,
        }
    }

    /// A cluster on the secure bus, with credentials made by `dynamite credentials`.
    fn secure(name: &str) -> Cluster {
        let mut c = Cluster::new(name);
        let creds = c.dir.join("bus");
        let out = Command::new(env!("CARGO_BIN_EXE_dynamite"))
            .args(["credentials", "--out"])
            .arg(&creds)
            .output()
            .expect("dynamite credentials runs");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        c.endpoint = c.endpoint.replacen("tcp/", "tls/", 1);
        c.secure = Some(creds);
        c
    }

    /// A test session presenting `role`'s certificate of this cluster's run.
    fn client_as(&self, role: bus::secure::Role) -> bus::Bus {
        let dir = self.secure.as_ref().expect("a secure cluster");
        bus::Bus::open(&bus::BusConfig {
            connect: vec![self.endpoint.clone()],
            secure: Some(bus::Secure {
                credentials: bus::secure::Credentials::open(dir, role).expect("credentials"),
                role,
            }),
            ..bus::BusConfig::default()
        })
        .expect("test client joins the secure bus")
    }

    fn args(&self, role: &str, extra: &[&str]) -> Vec<String> {
        let mut v: Vec<String> = vec![role.into()];
        if role == "router" {
            v.extend(["--listen".into(), self.endpoint.clone()]);
        } else {
            v.extend([
                "--run".into(),
                self.run.clone(),
                "--connect".into(),
                self.endpoint.clone(),
            ]);
        }
        if let Some(dir) = &self.secure {
            v.extend(["--secure".into(), dir.display().to_string()]);
        }
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    }

    fn router(&self) -> Proc {
        Proc::start(&self.dir, "router", &self.args("router", &[]))
    }

    fn learner(&self, name: &str, extra: &[&str]) -> Proc {
        let mut a = self.args("learner", CONFIG);
        a.extend(extra.iter().map(|s| s.to_string()));
        Proc::start(&self.dir, name, &a)
    }

    fn actor(&self, index: usize) -> Proc {
        self.actor_with(index, &[])
    }

    fn actor_with(&self, index: usize, extra: &[&str]) -> Proc {
        let mut a = self.args("actor", &["--index", &index.to_string()]);
        a.extend(extra.iter().map(|s| s.to_string()));
        Proc::start(&self.dir, &format!("actor{index}"), &a)
    }

    fn client(&self) -> bus::Bus {
        bus::Bus::open(&bus::BusConfig {
            connect: vec![self.endpoint.clone()],
            ..bus::BusConfig::default()
        })
        .expect("test client joins the bus")
    }

    fn keys(&self) -> proto::keys::Keys {
        proto::keys::Keys::new(&self.run).expect("valid run id")
    }
}

/// The learner's metrics as (iteration, scalars), from a subscription.
struct LearnerMetrics {
    sub: bus::Subscription,
    last: HashMap<String, f64>,
    iteration: u64,
}

impl LearnerMetrics {
    fn new(bus: &bus::Bus, keys: &proto::keys::Keys) -> Self {
        Self {
            sub: bus.subscribe(&keys.metrics("learner"), 4096).expect("subscribe"),
            last: HashMap::new(),
            iteration: 0,
        }
    }

    /// Waits until `pred(iteration, scalars)` holds for a published line; returns it.
    fn wait(
        &mut self,
        what: &str,
        mut pred: impl FnMut(u64, &HashMap<String, f64>) -> bool,
    ) -> (u64, HashMap<String, f64>) {
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            if let Some(m) = self.sub.recv_timeout(Duration::from_millis(100)) {
                let m = Metrics::decode(m.bytes.as_slice()).expect("learner metrics decode");
                self.iteration = m.iteration;
                self.last = m.scalars.into_iter().collect();
                if pred(self.iteration, &self.last) {
                    return (self.iteration, self.last.clone());
                }
            }
        }
        panic!(
            "timed out waiting for {what}; last iteration {} metrics {:?}",
            self.iteration, self.last
        );
    }
}

fn counter(m: &HashMap<String, f64>, name: &str) -> f64 {
    m.get(&format!("bus/counters/{name}")).copied().unwrap_or(0.0)
}

fn batch(m: &HashMap<String, f64>) -> f64 {
    m.get("batch_env_steps").copied().unwrap_or(0.0)
}

#[test]
fn a_killed_actor_is_dropped_and_a_restarted_one_rejoins_with_the_latest_weights() {
    let c = Cluster::new("actor-kill");
    let _router = c.router();
    let bus = c.client();
    let mut metrics = LearnerMetrics::new(&bus, &c.keys());
    let _learner = c.learner("learner", &[]);
    let _a0 = c.actor(0);
    let mut a1 = c.actor(1);
    let (it, _) = metrics.wait("3 full iterations", |it, m| it >= 3 && batch(m) == 64.0);
    a1.child.kill().expect("SIGKILL actor 1");
    let _ = a1.child.wait();
    let (lost_at, _) = metrics.wait("actor 1 counted as lost", |_, m| counter(m, "actors_lost") >= 1.0);
    assert!(lost_at >= it);
    let (short_at, m) = metrics.wait("iterations with actor 0 alone", |it, m| {
        it >= lost_at + 3 && batch(m) == 32.0
    });
    assert_eq!(m.get("bus/actors_live"), Some(&1.0));
    drop(a1);
    let _a1 = c.actor(1);
    // Its chunks are only admitted if produced by the current weights (synchronous mode).
    let (back_at, m) = metrics.wait("actor 1 back in the batch", |it, m| it > short_at && batch(m) == 64.0);
    assert!(
        counter(&m, "actors_rejoined") + counter(&m, "actor_restarts") >= 1.0,
        "{m:?}"
    );
    // A chunk the restarted actor made with weights that were already replaced is counted as
    // stale and dropped: the batch is exactly the two actors' columns.
    assert!(batch(&m) == 64.0);
    metrics.wait("training goes on", |it, m| it >= back_at + 2 && batch(m) == 64.0);
}

#[test]
fn a_killed_learner_resumes_from_its_last_checkpoint_and_actors_follow() {
    let c = Cluster::new("learner-kill");
    let _router = c.router();
    let bus = c.client();
    let mut metrics = LearnerMetrics::new(&bus, &c.keys());
    let mut learner = c.learner("learner", &[]);
    let _a0 = c.actor(0);
    let _a1 = c.actor(1);
    // An actor joins with its first heartbeat from its slot, which may come after its first
    // chunks: kill only once a checkpoint has been written after both joins were counted.
    let (joined_at, _) = metrics.wait("both actors joined", |_, m| counter(m, "actors_joined") >= 2.0);
    metrics.wait("a checkpoint after both joined", |it, _| it >= joined_at.max(4) + 3);
    learner.child.kill().expect("SIGKILL the learner");
    let _ = learner.child.wait();
    drop(learner);
    let ckpt = learner::latest_checkpoint(&c.dir.join("runs").join(&c.run).join("ckpt"))
        .expect("reading checkpoints")
        .expect("a complete checkpoint");
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ckpt.with_extension("train.json")).expect("train state")).expect("json");
    let saved = state["iteration"].as_u64().expect("iteration");
    assert!(saved >= 4 && saved.is_multiple_of(2), "checkpoint at {saved}");
    let mut resumed = c.learner("learner2", &["--resume"]);
    // The readiness line already said where it starts; the first update is the next iteration.
    let _ = resumed.alive();
    let (it, m) = metrics.wait("an iteration after the restart", |it, m| {
        it <= saved + 1 && m.get("env_steps").copied() == Some(((saved + 1) * 64) as f64)
    });
    assert_eq!(it, saved + 1);
    assert_eq!(batch(&m), 64.0, "both running actors follow the restarted learner");
    // The counters are run totals: they start from the checkpoint's, and count the resume.
    let saved_joins = state["extra"]["bus_counters"]["actors_joined"].as_f64();
    assert_eq!(saved_joins, Some(2.0), "the checkpoint saved the counters: {state}");
    assert_eq!(counter(&m, "learner_resumes"), 1.0, "{m:?}");
    assert!(counter(&m, "actors_joined") >= 2.0, "{m:?}");
    metrics.wait("training goes on", |it, _| it >= saved + 3);
    // The killed learner's lines past its checkpoint were set aside: each iteration once.
    let run_dir = c.dir.join("runs").join(&c.run);
    let iterations = |file: &str| -> Vec<u64> {
        std::fs::read_to_string(run_dir.join(file))
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["iteration"].as_u64())
            .collect()
    };
    let kept = iterations("metrics.jsonl");
    assert!(
        kept.windows(2).all(|w| w[0] < w[1]),
        "an iteration twice in metrics.jsonl: {kept:?}"
    );
    assert_eq!(kept[..saved as usize], (1..=saved).collect::<Vec<_>>());
    assert!(
        iterations("metrics.superseded.jsonl").iter().all(|&it| it > saved),
        "only lines past the checkpoint are set aside"
    );
}

#[test]
fn with_every_actor_gone_the_learner_says_what_it_waits_for_and_ends_at_its_budget() {
    let c = Cluster::new("actors-gone");
    let _router = c.router();
    let bus = c.client();
    let control = bus.subscribe(&c.keys().control(), 16).expect("subscribe to control");
    let mut metrics = LearnerMetrics::new(&bus, &c.keys());
    // A budget of 20 s, from the learner's start.
    let mut learner = c.learner("learner", &["--set", "train.minutes=0.3333"]);
    let started = Instant::now();
    let mut actors = [c.actor(0), c.actor(1)];
    metrics.wait("2 iterations", |it, _| it >= 2);
    for a in &mut actors {
        a.child.kill().expect("SIGKILL every actor");
        let _ = a.child.wait();
    }
    let status = loop {
        if let Ok(Some(status)) = learner.child.try_wait() {
            break status;
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "the learner is still waiting 60 s after the start of its 20 s budget"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "the learner ends cleanly at its budget: {status}");
    assert!(started.elapsed() >= Duration::from_secs(15), "it waited out its budget");
    let log = std::fs::read_to_string(c.dir.join("learner.log")).expect("learner log");
    assert!(
        log.contains("waiting for iteration"),
        "it says what it waits for:\n{log}"
    );
    assert!(log.contains("the time budget ran out while waiting"), "{log}");
    let finished = std::iter::from_fn(|| control.recv_timeout(Duration::from_millis(500)))
        .filter_map(|m| proto::RunControl::decode(m.bytes.as_slice()).ok())
        .any(|c| c.kind == proto::run_control::Kind::Finished as i32);
    assert!(finished, "the finish is announced");
}

#[test]
fn actors_and_the_evaluator_whose_learner_is_gone_say_so_and_stop() {
    let c = Cluster::new("learner-gone");
    let _router = c.router();
    let bus = c.client();
    let mut metrics = LearnerMetrics::new(&bus, &c.keys());
    let mut learner = c.learner("learner", &[]);
    let mut actors = [c.actor_with(0, &["--wait-s", "6"]), c.actor_with(1, &["--wait-s", "6"])];
    let mut evaluator = Proc::start(
        &c.dir,
        "evaluator",
        &c.args("evaluator", &["--wait-s", "6", "--runs-dir", "runs"]),
    );
    metrics.wait("2 iterations", |it, _| it >= 2);
    learner.child.kill().expect("SIGKILL the learner");
    let _ = learner.child.wait();
    let killed = Instant::now();
    for a in actors.iter_mut().chain(std::iter::once(&mut evaluator)) {
        let status = loop {
            if let Ok(Some(status)) = a.child.try_wait() {
                break status;
            }
            assert!(
                killed.elapsed() < Duration::from_secs(60),
                "{} still waits 60 s after its learner died",
                a.name
            );
            std::thread::sleep(Duration::from_millis(100));
        };
        assert!(!status.success(), "{} stops with an error", a.name);
        let log = std::fs::read_to_string(c.dir.join(format!("{}.log", a.name))).expect("the log");
        assert!(log.contains("the learner has been silent"), "{log}");
    }
    assert!(killed.elapsed() >= Duration::from_secs(5), "not before its --wait-s");
}

#[test]
fn a_restarted_router_is_rejoined_by_every_service_and_the_gap_is_counted() {
    let c = Cluster::new("router-restart");
    let mut router = c.router();
    let _learner = c.learner("learner", &[]);
    let _a0 = c.actor(0);
    let _a1 = c.actor(1);
    {
        let bus = c.client();
        let mut metrics = LearnerMetrics::new(&bus, &c.keys());
        metrics.wait("3 iterations", |it, _| it >= 3);
    }
    router.child.kill().expect("SIGKILL the router");
    let _ = router.child.wait();
    drop(router);
    let _router = Proc::start(&c.dir, "router2", &c.args("router", &[]));
    let bus = c.client();
    let mut metrics = LearnerMetrics::new(&bus, &c.keys());
    // A metrics line can be published between the check that saw the router gone and the one
    // that saw it back, so wait for both counts rather than expecting them on one line.
    let (it, _) = metrics.wait("the disconnect and the reconnect counted", |_, m| {
        counter(m, "bus_disconnects") >= 1.0 && counter(m, "bus_reconnects") >= 1.0
    });
    metrics.wait("full iterations after the restart", |i, m| {
        i >= it + 3 && batch(m) == 64.0
    });
}

#[test]
fn garbage_on_the_bus_is_rejected_counted_and_never_trained_on() {
    let c = Cluster::new("garbage");
    let _router = c.router();
    let bus = c.client();
    let keys = c.keys();
    let mut metrics = LearnerMetrics::new(&bus, &keys);
    let mut learner = c.learner("learner", &[]);
    let mut a0 = c.actor(0);
    let mut a1 = c.actor(1);
    metrics.wait("2 iterations", |it, _| it >= 2);
    let header = served_header(&bus, &keys);
    let evil = keys.traj("evil");
    let chunk = |header: proto::Header, obs_dim: usize| TrajectoryChunk {
        header: Some(header),
        actor_id: "evil".into(),
        n_envs: 1,
        steps: 8,
        obs: Some(Tensor::from_f32(&[8, 1, obs_dim], &vec![0.0; 8 * obs_dim])),
        ..Default::default()
    };
    bus.put(&evil, vec![0xde, 0xad, 0xbe, 0xef, 0xff, 0xff]).expect("put");
    bus.put(&evil, chunk(header.clone(), 47).encode_to_vec()).expect("put");
    bus.put(
        &evil,
        chunk(proto::Header::new("another-run", header.config_hash), 48).encode_to_vec(),
    )
    .expect("put");
    bus.put(
        &evil,
        chunk(proto::Header::new(&c.run, header.config_hash ^ 1), 48).encode_to_vec(),
    )
    .expect("put");
    bus.put(&evil, vec![0u8; 2 << 20]).expect("put");
    bus.put(&keys.weights(), vec![1, 2, 3]).expect("put");
    bus.put(&keys.heartbeat("evil"), vec![9; 17]).expect("put");
    let (_, m) = metrics.wait("every kind of garbage counted", |_, m| {
        ["malformed", "shape", "foreign_run", "foreign_config", "oversized"]
            .iter()
            .all(|k| counter(m, &format!("rejected_{k}")) >= 1.0)
    });
    let (it, _) = metrics.wait("training goes on", |it, _| it >= 2);
    let (_, m2) = metrics.wait("more iterations", |i, _| i >= it + 2);
    assert_eq!(batch(&m2), 64.0, "no garbage sample in the batch");
    assert_eq!(
        m.get("bus/actors_live"),
        Some(&2.0),
        "the garbage did not register an actor"
    );
    assert!(learner.alive() && a0.alive() && a1.alive(), "nothing crashed");
}

/// The README's first command, small: `dynamite up` starts router, learner, actors and
/// evaluator, trains until its budget, and leaves a complete run directory.
#[test]
fn up_runs_a_whole_experiment_and_leaves_a_complete_run_directory() {
    let dir = std::env::temp_dir().join(format!("dynamite-dist-up-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let mut args: Vec<String> = [
        "up",
        "--run",
        "smoke",
        "--minutes",
        "0.25",
        "--plain",
        "--eval-suite",
        "push",
        "--eval-suite-episodes",
        "1",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.extend(CONFIG.iter().map(|s| s.to_string()));
    args.extend(["--set".into(), "dist.eval_episodes=2".into()]);
    let out = Command::new(env!("CARGO_BIN_EXE_dynamite"))
        .current_dir(&dir)
        .args(&args)
        .output()
        .expect("up runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = dir.join("runs").join("smoke");
    for f in [
        "config.toml",
        "metrics.jsonl",
        "eval/eval.jsonl",
        "logs/learner.log",
        "logs/actor0.log",
        "logs/actor1.log",
    ] {
        assert!(run.join(f).exists(), "{f} missing; stdout:\n{stdout}");
    }
    let ckpt = learner::latest_checkpoint(&run.join("ckpt"))
        .expect("read")
        .expect("a final checkpoint");
    let final_version: u64 = ckpt
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n[1..].parse().ok())
        .expect("v<version>");
    let evals = std::fs::read_to_string(run.join("eval/eval.jsonl")).expect("eval results");
    let last: serde_json::Value = serde_json::from_str(evals.lines().last().expect("a line")).expect("json");
    assert_eq!(
        last["policy_version"], final_version,
        "the evaluator evaluated the final checkpoint"
    );
    assert!(stdout.contains("run directory"), "{stdout}");
    let suite = run.join(format!("eval/v{final_version:06}.suite/suite.json"));
    let suite: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&suite).expect("the final checkpoint's suite")).expect("json");
    assert_eq!(
        suite["push_recovery"]["magnitudes"].as_array().map(Vec::len),
        Some(7),
        "push recovery at every magnitude: {suite}"
    );
}

/// Joins the run as an actor process with token `instance`, asking for slot `wanted`.
fn join(
    bus: &bus::Bus,
    keys: &proto::keys::Keys,
    header: &proto::Header,
    instance: u64,
    wanted: Option<usize>,
) -> proto::JoinReply {
    let request = proto::JoinRequest {
        header: Some(header.clone()),
        instance,
        wanted_index: wanted.map_or(-1, |k| k as i64),
    };
    let reply = bus
        .request(&keys.join(instance), request.encode_to_vec(), Duration::from_secs(5))
        .expect("request")
        .expect("the learner answers a join");
    proto::JoinReply::decode(reply.as_slice()).expect("a join reply")
}

/// A spare actor (started with every slot held) waits, then takes over the env columns of a
/// killed actor once it falls silent, and batches are whole again. A chunk for actor a1's
/// columns with another token, as any holder of an actor certificate could send, is dropped
/// and counted.
#[test]
fn a_spare_actor_takes_over_a_killed_actors_columns_and_a_forged_slot_is_refused() {
    let c = Cluster::new("spare");
    let _router = c.router();
    let bus = c.client();
    let keys = c.keys();
    let mut metrics = LearnerMetrics::new(&bus, &keys);
    let traj = bus.subscribe(&keys.traj("a1"), 256).expect("subscribe");
    let mut learner = c.learner("learner", &[]);
    let mut a0 = c.actor(0);
    let a1 = c.actor(1);
    metrics.wait("2 iterations", |it, _| it >= 2);
    let mut spare = Proc::start_until(&c.dir, "spare", &c.args("actor", &[]), "spare actor");
    let header = served_header(&bus, &keys);
    let refused = join(&bus, &keys, &header, 0xfeed, Some(1));
    assert!(!refused.admitted, "a held slot was given away: {refused:?}");
    let real = traj.recv_timeout(PATIENCE).expect("a chunk of a1");
    let mut forged = TrajectoryChunk::decode(real.bytes.as_slice()).expect("decodes");
    forged.instance ^= 1;
    forged.seq += 1000;
    bus.put(&keys.traj("a1"), forged.encode_to_vec()).expect("put");
    let (it, _) = metrics.wait("the forged chunk dropped", |_, m| {
        counter(m, "chunks_unassigned") >= 1.0
    });
    let (_, m) = metrics.wait("more iterations", |i, _| i > it);
    assert_eq!(batch(&m), 64.0);
    assert_eq!(
        counter(&m, "chunks_lost"),
        0.0,
        "the forged sequence number never reached the gate"
    );
    drop(a1);
    spare.wait_line("ready actor a1", &c.dir);
    let (it, _) = metrics.wait("a1 lost", |_, m| counter(m, "actors_lost") >= 1.0);
    let (_, m) = metrics.wait("whole batches again", |i, m| i >= it + 2 && batch(m) == 64.0);
    assert!(
        counter(&m, "joins_refused") >= 2.0,
        "the spare and the test were refused first"
    );
    assert!(learner.alive() && a0.alive() && spare.alive(), "nothing crashed");
}

/// The run spec the learner serves.
fn served_spec(bus: &bus::Bus, keys: &proto::keys::Keys) -> RunSpec {
    RunSpec::decode(
        bus.get(&keys.spec(), Duration::from_secs(10))
            .expect("get")
            .expect("the learner serves its spec")
            .as_slice(),
    )
    .expect("spec decodes")
}

/// The configuration the learner serves in its spec.
fn served_config(bus: &bus::Bus, keys: &proto::keys::Keys) -> spec::RunConfig {
    spec::RunConfig::from_toml(&served_spec(bus, keys).config_toml).expect("the served config parses")
}

/// The run's header, as the learner serves it with its spec.
fn served_header(bus: &bus::Bus, keys: &proto::keys::Keys) -> proto::Header {
    served_spec(bus, keys).header.expect("header")
}

/// Made-up actors cannot grow the learner: heartbeats from 20,000 ids with the run's header,
/// none from the holder of a slot, are dropped and counted; the learner tracks only its two
/// actors, training goes on with whole batches and the metrics lines stay small (the flood made
/// them 2.3 MB each before actors were bounded).
#[test]
fn a_flood_of_made_up_actors_is_bounded_and_training_goes_on() {
    let c = Cluster::new("flood");
    let _router = c.router();
    let bus = c.client();
    let keys = c.keys();
    let mut metrics = LearnerMetrics::new(&bus, &keys);
    let mut learner = c.learner("learner", &[]);
    let mut a0 = c.actor(0);
    let mut a1 = c.actor(1);
    metrics.wait("2 iterations", |it, _| it >= 2);
    let header = served_header(&bus, &keys);
    for i in 0..20_000 {
        let id = format!("f{i}");
        let hb = proto::Heartbeat {
            header: Some(header.clone()),
            actor_id: id.clone(),
            n_envs: 4,
            ..Default::default()
        };
        bus.put(&keys.heartbeat(&id), hb.encode_to_vec()).expect("put");
    }
    let (it, _) = metrics.wait("the flood dropped", |_, m| counter(m, "heartbeats_unassigned") >= 100.0);
    let (_, m) = metrics.wait("more iterations", |i, _| i >= it + 2);
    assert_eq!(batch(&m), 64.0, "whole batches from the real actors");
    let tracked = m
        .keys()
        .filter(|k| k.starts_with("bus/actors/") && k.ends_with("/envs"))
        .count();
    assert_eq!(tracked, 2, "only the real actors are tracked");
    let lines = std::fs::read_to_string(c.dir.join("runs").join(&c.run).join("metrics.jsonl")).expect("metrics");
    let longest = lines.lines().map(str::len).max().unwrap_or(0);
    assert!(longest < 16_000, "a metrics line of {longest} bytes");
    assert!(learner.alive() && a0.alive() && a1.alive(), "nothing crashed");
}

/// Chunks with huge rewards from an admitted actor (the test joins for the slot no real actor
/// holds). One of 3e38 (finite: its returns overflow) is beyond what the run's envs can produce
/// (`sim::bounds`): it is rejected as `out_of_range` and counted (before bounds, its update
/// went NaN and the NaN weights were saved, announced and could not be loaded by `eval` or
/// `--resume`). Then chunks at the largest reward the bounds admit, every step: the updates stay
/// finite (or are skipped), and the next checkpoint loads.
#[test]
fn a_poisoned_chunk_is_refused_and_the_largest_admitted_rewards_leave_a_loadable_checkpoint() {
    let c = Cluster::new("poison");
    let _router = c.router();
    let bus = c.client();
    let keys = c.keys();
    let mut metrics = LearnerMetrics::new(&bus, &keys);
    let traj = bus.subscribe(&keys.traj_all(), 256).expect("subscribe");
    // One actor for the batch's 8 columns: each iteration goes ahead at its timeout with 4.
    let mut learner = c.learner("learner", &["--set", "dist.iteration_timeout_s=3"]);
    let _a0 = c.actor(0);
    metrics.wait("an iteration", |it, _| it >= 1);
    while traj.try_recv().is_some() {}
    let real = traj.recv_timeout(PATIENCE).expect("a fresh chunk of actor 0");
    let mut forged = TrajectoryChunk::decode(real.bytes.as_slice()).expect("decodes");
    let steps = forged.steps as usize * forged.n_envs as usize;
    let header = served_header(&bus, &keys);
    let largest = served_config(&bus, &keys);
    let largest = learner::service::chunk_bounds(&largest.sim, largest.ppo.gamma).reward;
    let slot = join(&bus, &keys, &header, 0xbad, Some(1));
    assert!(slot.admitted && slot.index == 1 && slot.env_offset == 4, "{slot:?}");
    forged.actor_id = "a1".into();
    forged.instance = 0xbad;
    forged.env_offset = 4;
    let shape = [forged.steps as usize, forged.n_envs as usize];
    forged.seq = 0;
    forged.rewards = Some(Tensor::from_f32(&shape, &vec![3e38; steps]));
    bus.put(&keys.traj("a1"), forged.encode_to_vec()).expect("put");
    let (refused, _) = metrics.wait("the poisoned chunk refused", |_, m| {
        counter(m, "rejected_out_of_range") >= 1.0
    });
    // Rewards at the bound, for several iterations (each waits for column 4..8 at its timeout).
    forged.rewards = Some(Tensor::from_f32(&shape, &vec![-largest; steps]));
    for seq in 1..=3 {
        // As fresh as actor 0's newest chunk, so that the learner does not drop it as stale.
        while traj.try_recv().is_some() {}
        let fresh = std::iter::repeat_with(|| traj.recv_timeout(PATIENCE).expect("a fresh chunk"))
            .find(|m| m.key.ends_with("/a0"))
            .expect("a chunk of actor 0");
        forged.policy_version = TrajectoryChunk::decode(fresh.bytes.as_slice())
            .expect("decodes")
            .policy_version;
        forged.seq = seq;
        bus.put(&keys.traj("a1"), forged.encode_to_vec()).expect("put");
    }
    metrics.wait("an update on the largest rewards", |it, m| {
        it > refused && batch(m) == 64.0
    });
    let (_, m) = metrics.wait("a checkpoint after the largest rewards", |it, _| it >= refused + 4);
    assert_eq!(
        counter(&m, "rejected_out_of_range"),
        1.0,
        "only the poisoned chunk is refused"
    );
    let ckpt = learner::latest_checkpoint(&c.dir.join("runs").join(&c.run).join("ckpt"))
        .expect("read")
        .expect("a checkpoint");
    policy::checkpoint::load_model(&ckpt, &spec::obs_layout(), None, &candle_core::Device::Cpu)
        .expect("the checkpoint after the poisoned update loads (its weights are finite)");
    assert!(learner.alive(), "the learner is still training");
}

/// A `dynamite up` process whose stdout lines arrive on a channel; asked to stop (SIGINT, so
/// that it stops its children) when dropped.
struct Up {
    child: Child,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl Drop for Up {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = Command::new("kill")
                .args(["-INT", &self.child.id().to_string()])
                .status();
            let start = Instant::now();
            while start.elapsed() < Duration::from_secs(60) && matches!(self.child.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = self.child.kill();
        }
    }
}

impl Up {
    fn start(dir: &Path, args: &[String]) -> Up {
        let mut child = Command::new(env!("CARGO_BIN_EXE_dynamite"))
            .current_dir(dir)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::from(std::fs::File::create(dir.join("up.log")).expect("log")))
            .spawn()
            .expect("up starts");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Up {
            child,
            lines: rx,
            seen: Vec::new(),
        }
    }

    /// Waits for a line for which `pred` holds; returns it.
    fn wait_line(&mut self, what: &str, pred: impl Fn(&str) -> bool) -> String {
        let start = Instant::now();
        while start.elapsed() < PATIENCE {
            match self.lines.recv_timeout(Duration::from_millis(100)) {
                Ok(line) => {
                    self.seen.push(line.clone());
                    if pred(&line) {
                        return line;
                    }
                }
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            }
        }
        panic!("up printed no line with {what}:\n{}", self.seen.join("\n"));
    }

    /// The pid `up` printed for service `name`'s latest start (waiting for the first).
    fn pid_of(&mut self, name: &str) -> String {
        let prefix = format!("up: started {name} (pid ");
        let seen = self.seen.iter().rev().find(|l| l.starts_with(&prefix)).cloned();
        let line = seen.unwrap_or_else(|| self.wait_line(&prefix, |l| l.starts_with(&prefix)));
        line[prefix.len()..].trim_end_matches(')').to_string()
    }

    /// Waits for a per-iteration line at iteration `at_least` or later.
    fn wait_iteration(&mut self, at_least: u64) -> u64 {
        let line = self.wait_line(&format!("iteration >= {at_least}"), |l| {
            iteration_of(l).is_some_and(|it| it >= at_least)
        });
        iteration_of(&line).unwrap_or(0)
    }
}

fn iteration_of(line: &str) -> Option<u64> {
    line.strip_prefix("it ")?.split_whitespace().next()?.parse().ok()
}

fn sigkill(pid: &str) {
    let status = Command::new("kill").args(["-KILL", pid]).status().expect("kill runs");
    assert!(status.success(), "kill -KILL {pid}");
}

/// `up` heals its run: an actor killed with SIGKILL is started again, then the learner killed
/// with SIGKILL is started again from its newest checkpoint; each restart is printed and shown
/// in the live view, training goes on, and the run ends at its budget with every iteration
/// once in its metrics.
#[test]
fn up_restarts_a_killed_actor_and_a_killed_learner_from_its_checkpoint() {
    let dir = std::env::temp_dir().join(format!("dynamite-dist-heal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let mut args: Vec<String> = ["up", "--run", "heal", "--minutes", "1.0", "--plain", "--no-evaluator"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.extend(CONFIG.iter().map(|s| s.to_string()));
    let mut up = Up::start(&dir, &args);
    let learner_pid = up.pid_of("learner");
    let actor_pid = up.pid_of("actor0");
    let before = up.wait_iteration(3);
    sigkill(&actor_pid);
    up.wait_line("actor0's restart", |l| {
        l.starts_with("up: restarted actor0 (restart 1)")
    });
    let new_actor = up.pid_of("actor0");
    assert_ne!(new_actor, actor_pid);
    // Long enough for the restarted actor's chunks to be in and a checkpoint to count them.
    let line = up.wait_line("both actors training again", |l| {
        iteration_of(l).is_some_and(|it| it >= before + 5) && l.contains("actors 2")
    });
    // Three iterations later (each needs actor0's chunk again, since it is live) a checkpoint
    // holds the count of its restart: iterations here take milliseconds, and the restarted
    // actor's first chunk can follow its first heartbeat by less than one.
    let trained = up.wait_iteration(iteration_of(&line).unwrap_or(0) + 3);
    sigkill(&learner_pid);
    up.wait_line("the learner's restart from its checkpoint", |l| {
        l.starts_with("up: restarted learner (restart 1), from its newest checkpoint")
    });
    let line = up.wait_line("an iteration after the learner's restart", |l| {
        iteration_of(l).is_some() && l.contains("restarts actor0 1, learner 1")
    });
    assert!(iteration_of(&line) >= Some(2), "{line}");
    let status = up.child.wait().expect("up exits");
    assert!(status.success(), "up: {status}\n{}", up.seen.join("\n"));
    let metrics = std::fs::read_to_string(dir.join("runs/heal/metrics.jsonl")).expect("metrics");
    let iterations: Vec<u64> = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["iteration"].as_u64())
        .collect();
    let n = iterations.len() as u64;
    assert_eq!(iterations, (1..=n).collect::<Vec<_>>(), "each iteration once");
    assert!(
        n > trained,
        "training went on after the learner's restart: {n} <= {trained}"
    );
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().expect("a line")).expect("json");
    assert_eq!(last["batch_env_steps"], 64, "the batch is whole again: {last}");
    // Run totals: the restarted learner went on from its checkpoint's counters, which only
    // the first learner can have seen (actor0's sequence starting again).
    let counters = &last["bus"]["counters"];
    assert_eq!(counters["learner_resumes"], 1, "{counters}");
    assert!(counters["actor_restarts"].as_u64() >= Some(1), "{counters}");
}

/// The randomization curriculum over the bus: the learner widens the scale after qualifying
/// iterations (a gate every iteration with an ended episode passes here), logs it per iteration
/// and broadcasts it with the weights the actors collect with.
#[test]
fn the_curriculum_scale_widens_and_travels_with_the_weights() {
    let c = Cluster::new("curriculum");
    let _router = c.router();
    let bus = c.client();
    let keys = c.keys();
    let weights = bus.subscribe(&keys.weights(), 4096).expect("subscribe to weights");
    let mut metrics = LearnerMetrics::new(&bus, &keys);
    let _learner = c.learner(
        "learner",
        &[
            "--set",
            "task.randomization_curriculum.enabled=true",
            "--set",
            "task.randomization_curriculum.step=0.25",
            "--set",
            "task.randomization_curriculum.min_length_fraction=0.0",
            "--set",
            "task.randomization_curriculum.max_tracking_error=100.0",
        ],
    );
    let _a0 = c.actor(0);
    let _a1 = c.actor(1);
    let (_, first) = metrics.wait("the first iteration", |_, _| true);
    assert_eq!(
        first.get("randomization_scale").copied(),
        Some(0.0),
        "starts at the nominal point"
    );
    let (it, m) = metrics.wait("the scale to widen", |_, m| {
        m.get("randomization_scale").copied().unwrap_or(0.0) >= 0.5
    });
    let scale = m["randomization_scale"];
    assert!(
        (scale * 4.0 - (scale * 4.0).round()).abs() < 1e-6,
        "in steps of 0.25: {scale}"
    );
    // The weights of the next iterations carry a scale at least as wide.
    let start = Instant::now();
    let mut seen = None;
    while start.elapsed() < PATIENCE && seen.is_none() {
        if let Some(msg) = weights.recv_timeout(Duration::from_millis(100)) {
            let w = proto::Weights::decode(msg.bytes.as_slice()).expect("weights decode");
            if w.version > it {
                seen = Some(w.randomization_scale);
            }
        }
    }
    let sent = seen.expect("weights after the widened iteration");
    assert!(f64::from(sent) >= scale - 1e-6, "broadcast {sent} < logged {scale}");
}

/// The attacks an open bus allowed, against a secure run: each fails at the router, and the run
/// trains on as if nothing happened.
#[test]
fn a_secure_run_is_closed_to_outsiders_and_an_actor_certificate_cannot_steer_it() {
    use bus::secure::Role;
    let c = Cluster::secure("secure");
    let _router = c.router();
    let mut learner = c.learner("learner", &[]);
    let mut a0 = c.actor(0);
    let mut a1 = c.actor(1);
    let watch = c.client_as(Role::Watch);
    let keys = c.keys();
    let mut metrics = LearnerMetrics::new(&watch, &keys);
    metrics.wait("2 iterations", |it, _| it >= 2);

    // No credentials of the run: plain TCP to the TLS port, and another run's certificates.
    let quick = Duration::from_secs(3);
    let plain = bus::Bus::open(&bus::BusConfig {
        connect: vec![c.endpoint.replacen("tls/", "tcp/", 1)],
        connect_timeout: quick,
        ..bus::BusConfig::default()
    });
    assert!(plain.is_err(), "a plain TCP session joined");
    let other = bus::secure::Credentials::generate(&c.dir.join("other-run"), &[]).expect("credentials");
    let foreign = bus::Bus::open(&bus::BusConfig {
        connect: vec![c.endpoint.clone()],
        connect_timeout: quick,
        secure: Some(bus::Secure {
            credentials: other,
            role: Role::Learner,
        }),
        ..bus::BusConfig::default()
    });
    assert!(foreign.is_err(), "another run's learner certificate joined");

    // An actor's certificate: stop the run, replace the weights with a far-future version,
    // announce a checkpoint, fetch one.
    let intruder = c.client_as(Role::Actor);
    let header = served_header(&intruder, &keys);
    let latest = intruder
        .get(&keys.weights_latest(), Duration::from_secs(5))
        .expect("get")
        .expect("actors may fetch weights");
    let mut forged = proto::Weights::decode(latest.as_slice()).expect("weights");
    forged.version = 1_000_000;
    for _ in 0..5 {
        let finished = proto::RunControl {
            header: Some(header.clone()),
            kind: proto::run_control::Kind::Finished as i32,
            final_version: 1,
        };
        intruder.put(&keys.control(), finished.encode_to_vec()).expect("put");
        intruder.put(&keys.weights(), forged.encode_to_vec()).expect("put");
        intruder.put(&keys.ckpt_announce(), vec![1, 2, 3]).expect("put");
        std::thread::sleep(Duration::from_millis(100));
    }
    let (it, _) = metrics.wait("training goes on", |it, _| it >= 2);
    let (_, after) = metrics.wait("3 more iterations", |i, _| i >= it + 3);
    assert_eq!(batch(&after), 64.0, "both actors still collect");
    assert_eq!(
        counter(&after, "rejected_future_version"),
        0.0,
        "the forged weights never reached an actor"
    );
    assert!(
        learner.alive() && a0.alive() && a1.alive(),
        "no service was told to stop"
    );
    let ckpt = learner::latest_checkpoint(&c.dir.join("runs").join(&c.run).join("ckpt"))
        .expect("read")
        .expect("a checkpoint");
    let version: u64 = ckpt
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n[1..].parse().ok())
        .expect("v<version>");
    assert_eq!(
        intruder
            .get(&keys.ckpt_bytes(version), Duration::from_secs(2))
            .expect("get"),
        None,
        "an actor fetched a checkpoint"
    );
    assert!(
        watch
            .get(&keys.ckpt_bytes(version), Duration::from_secs(5))
            .expect("get")
            .is_some(),
        "watch reads checkpoints"
    );
}
