//! The evaluator service (`dynamite evaluator`): follows the learner's checkpoint announcements, fetches each
//! checkpoint's bytes over the bus (no shared filesystem), runs the in-distribution evaluation
//! on it, writes `runs/<run>/eval/v<version>.json` and publishes the result as metrics. When
//! several checkpoints are waiting it evaluates the newest and counts the ones it skipped.

use std::collections::BTreeSet;
use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use actor::CheckpointDriver;
use anyhow::Context;
use prost::Message;
use proto::counter::{Counter, Counters};
use proto::validate::{Expect, decode_checkpoint, decode_for_run, decode_spec};
use proto::{CheckpointAnnounce, Metrics, RunControl};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::walking::WalkingEval;

use bus::{Bus, Shutdown, announce_ready, get_until};
use proto::keys::Keys;
use spec::RunConfig;

/// One evaluated checkpoint (`eval/vNNNNNN.json`, a line of `eval/eval.jsonl`, and the
/// evaluator's metrics message).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluatorLine {
    /// The in-distribution evaluation.
    #[serde(flatten)]
    pub eval: WalkingEval,
    /// Its wall time, s.
    pub eval_seconds: f64,
    /// The suite run on the checkpoint, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub suite: Option<SuiteRun>,
    /// The evaluator's counters so far.
    #[serde(default)]
    pub counters: std::collections::BTreeMap<String, u64>,
}

/// Where a suite's results went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteRun {
    /// Suite name.
    pub name: String,
    /// Its output directory.
    pub dir: PathBuf,
    /// Its wall time, s.
    pub seconds: f64,
}

/// What an evaluator evaluates, and where it writes (its configuration comes from the learner).
#[derive(Debug, Clone)]
pub struct EvaluatorRun {
    /// The run id.
    pub run: String,
    /// Where results go (`<runs-dir>/<run>/eval/`).
    pub out_dir: PathBuf,
    /// Episodes per checkpoint (default: the run's `dist.eval_episodes`).
    pub episodes: Option<usize>,
    /// Evaluation seed.
    pub seed: u64,
    /// A suite to run beyond the in-distribution evaluation (`id`: none): `sweeps`, `push`,
    /// `all` or `representation`, on the final checkpoint and every `suite_every` versions.
    pub suite: String,
    /// Run `suite` on every version divisible by this (0: the final checkpoint only).
    pub suite_every: u64,
    /// Episodes per sweep level / push magnitude of the suite.
    pub suite_episodes: usize,
    /// How long to wait for the learner's configuration.
    pub wait: Duration,
}

/// Runs the evaluator until the learner finishes the run (and its final checkpoint is
/// evaluated) or it is stopped.
pub fn run(bus: Bus, keys: Keys, args: &EvaluatorRun, shutdown: &Shutdown) -> anyhow::Result<()> {
    let spec_bytes = get_until(&bus, &keys.spec(), args.wait, shutdown)?
        .context("no learner answered with the run's configuration")?;
    let spec = decode_spec(&spec_bytes, &args.run, &proto::Limits::default())?;
    let cfg = RunConfig::from_toml(&spec.config_toml)?;
    let header = spec.header.clone().context("spec without header")?;
    let expect = Expect {
        run_id: args.run.clone(),
        config_hash: header.config_hash,
        limits: cfg.limits(),
    };
    let announces = bus.subscribe(&keys.ckpt_announce(), 256)?;
    let control = bus.subscribe(&keys.control(), 16)?;
    // The learner's metrics, one per iteration, are its sign of life: an evaluator whose learner
    // has been silent for `wait` (and that has nothing left to evaluate) stops, saying so.
    let learner_metrics = bus.subscribe(&keys.metrics("learner"), 64)?;
    let mut learner_heard = std::time::Instant::now();
    let mut last_status = std::time::Instant::now();
    let out_dir = args.out_dir.clone();
    std::fs::create_dir_all(&out_dir)?;
    let episodes = args.episodes.unwrap_or(cfg.dist.eval_episodes);
    let mut counters = Counters::default();
    let mut waiting: BTreeSet<u64> = BTreeSet::new();
    let mut final_version: Option<u64> = None;
    let mut suites_done: BTreeSet<u64> = BTreeSet::new();
    let mut last_fetched: Option<(u64, Vec<u8>)> = None;
    let mut done_up_to = 0u64;
    let publish = |bus: &bus::Bus, version: u64, env_steps: u64, line: serde_json::Value| -> anyhow::Result<()> {
        let mut scalars = std::collections::BTreeMap::new();
        proto::scalars::scalars("", &line, &mut scalars);
        let m = Metrics {
            header: Some(header.clone()),
            source: "evaluator".into(),
            iteration: version,
            env_steps,
            scalars: scalars.into_iter().collect(),
            json: line.to_string(),
        };
        bus.put(&keys.metrics("evaluator"), m.encode_to_vec())?;
        Ok(())
    };
    // Tell the learner an evaluator follows this run (it keeps serving the final checkpoint).
    publish(&bus, 0, 0, json!({ "ready": true }))?;
    announce_ready("evaluator", &args.run);
    let mut env_steps_of = std::collections::BTreeMap::new();
    while !shutdown.requested() {
        while learner_metrics.try_recv().is_some() {
            learner_heard = std::time::Instant::now();
        }
        let silent = learner_heard.elapsed();
        if waiting.is_empty() && final_version.is_none() {
            if silent > args.wait {
                anyhow::bail!(
                    "the learner has been silent for {:.0} s (no metrics, no checkpoint; `--wait-s` {:.0}): \
                     the evaluator stops after v{done_up_to}",
                    silent.as_secs_f64(),
                    args.wait.as_secs_f64()
                );
            }
            if silent > Duration::from_secs(60) && last_status.elapsed() > Duration::from_secs(30) {
                last_status = std::time::Instant::now();
                tracing::warn!(
                    "no word from the learner for {:.0} s (evaluated up to v{done_up_to}; stopping at {:.0} s)",
                    silent.as_secs_f64(),
                    args.wait.as_secs_f64()
                );
            }
        }
        while let Some(m) = control.try_recv() {
            match decode_for_run::<RunControl>(&m.bytes, &expect) {
                Ok(c) if c.kind == proto::run_control::Kind::Finished as i32 => final_version = Some(c.final_version),
                Ok(_) => {}
                Err(e) => counters.add(Counter::rejected(&e), 1),
            }
        }
        if let Some(m) = announces.recv_timeout(Duration::from_millis(200)) {
            match decode_for_run::<CheckpointAnnounce>(&m.bytes, &expect) {
                Ok(a) if a.version > done_up_to => {
                    learner_heard = std::time::Instant::now();
                    env_steps_of.insert(a.version, a.env_steps);
                    waiting.insert(a.version);
                }
                Ok(_) => {}
                Err(e) => {
                    counters.add(Counter::rejected(&e), 1);
                    tracing::warn!("rejected checkpoint announcement: {e}");
                }
            }
            continue;
        }
        if let Some(f) = final_version {
            if done_up_to >= f {
                // The final checkpoint may have been evaluated before the learner said it was
                // the final one: its suite is still owed.
                // The learner may be gone by now: the suite runs on the bytes already fetched.
                if let Some((v, bytes)) = last_fetched.as_ref().filter(|(v, _)| *v == f && args.suite != "id")
                    && !suites_done.contains(&f)
                {
                    let req = SuiteRequest {
                        suite: args.suite.as_str(),
                        episodes: args.suite_episodes,
                        out: out_dir.join(format!("v{v:06}.suite")),
                    };
                    match evaluate_version(bytes, &expect, &spec.sim_preset, &cfg, *v, 1, args.seed, Some(req)) {
                        Ok(line) => tracing::info!("v{f}: suite {:?}", line.suite),
                        Err(e) => tracing::warn!("checkpoint v{f}: suite failed: {e:#}"),
                    }
                }
                break;
            }
            waiting.insert(f);
        }
        let Some(&version) = waiting.iter().next_back() else {
            continue;
        };
        counters.add(Counter::CheckpointsSkipped, (waiting.len() - 1) as u64);
        waiting.clear();
        let wants_suite = args.suite != "id"
            && (final_version == Some(version) || (args.suite_every > 0 && version % args.suite_every == 0));
        let suite = wants_suite.then(|| SuiteRequest {
            suite: args.suite.as_str(),
            episodes: args.suite_episodes,
            out: out_dir.join(format!("v{version:06}.suite")),
        });
        if wants_suite {
            suites_done.insert(version);
        }
        let result = fetch_checkpoint(&bus, &keys, version, shutdown).and_then(|bytes| {
            let line = evaluate_version(
                &bytes,
                &expect,
                &spec.sim_preset,
                &cfg,
                version,
                episodes,
                args.seed,
                suite,
            );
            last_fetched = Some((version, bytes));
            line
        });
        match result {
            Ok(mut line) => {
                line.counters = counters.by_name();
                let doc = spec::json::document(&line);
                let path = out_dir.join(format!("v{version:06}.json"));
                policy::checkpoint::write_atomic(&path, &serde_json::to_vec_pretty(&doc)?)?;
                let mut log = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(out_dir.join("eval.jsonl"))
                    .with_context(|| format!("opening {}", out_dir.join("eval.jsonl").display()))?;
                writeln!(log, "{doc}").with_context(|| format!("writing {}", out_dir.join("eval.jsonl").display()))?;
                publish(&bus, version, env_steps_of.get(&version).copied().unwrap_or(0), doc)?;
                tracing::info!(
                    "v{version}: timeouts {:.2}, tracking {:.3} m/s",
                    line.eval.timeout_fraction,
                    line.eval.tracking_error_xy.unwrap_or(f64::NAN)
                );
                done_up_to = version;
            }
            Err(e) => {
                counters.add(Counter::CheckpointsFailed, 1);
                tracing::warn!("checkpoint v{version}: {e:#}");
                done_up_to = done_up_to.max(version);
            }
        }
    }
    println!("finished evaluator up to v{done_up_to}");
    Ok(())
}

/// A suite to run on a checkpoint after its in-distribution evaluation.
struct SuiteRequest<'a> {
    suite: &'a str,
    episodes: usize,
    out: PathBuf,
}

/// Fetches checkpoint `version`'s bytes over the bus.
fn fetch_checkpoint(
    bus: &bus::Bus,
    keys: &proto::keys::Keys,
    version: u64,
    shutdown: &bus::Shutdown,
) -> anyhow::Result<Vec<u8>> {
    get_until(bus, &keys.ckpt_bytes(version), Duration::from_secs(30), shutdown)?
        .with_context(|| format!("checkpoint v{version} not served"))
}

/// Evaluates checkpoint `version` from its fetched bytes (and runs `suite` on it).
#[allow(clippy::too_many_arguments)]
fn evaluate_version(
    bytes: &[u8],
    expect: &Expect,
    sim_preset: &str,
    cfg: &RunConfig,
    version: u64,
    episodes: usize,
    seed: u64,
    suite: Option<SuiteRequest>,
) -> anyhow::Result<EvaluatorLine> {
    let ckpt = decode_checkpoint(bytes, expect)?;
    let driver = || -> anyhow::Result<CheckpointDriver> {
        let p = rollout::policy_from_checkpoint(&ckpt, &spec::obs_layout(), sim_preset)?;
        if p.meta.policy_version != version {
            anyhow::bail!("asked for v{version}, got v{}", p.meta.policy_version);
        }
        Ok(CheckpointDriver::new(p.model, p.meta.normalizer, version, 1))
    };
    let mut id_driver = driver()?;
    let t0 = std::time::Instant::now();
    let eval = crate::walking::evaluate(
        &mut id_driver,
        cfg.sim.clone(),
        episodes,
        episodes,
        seed,
        cfg.dist.eval_threads,
    )?;
    let mut line = EvaluatorLine {
        eval,
        eval_seconds: t0.elapsed().as_secs_f64(),
        suite: None,
        counters: Default::default(),
    };
    if let Some(req) = suite {
        let mut driver = driver()?;
        let t1 = std::time::Instant::now();
        crate::suite::run_suite(
            &mut driver,
            cfg.sim.clone(),
            req.suite,
            req.episodes,
            seed,
            cfg.dist.eval_threads,
            &format!("v{version:06}"),
            &req.out,
        )?;
        line.suite = Some(SuiteRun {
            name: req.suite.into(),
            dir: req.out,
            seconds: t1.elapsed().as_secs_f64(),
        });
    }
    Ok(line)
}
