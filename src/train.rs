//! `dynamite train`: single-process PPO (env batch + policy + update, no bus), with a progress
//! bar, per-iteration JSONL metrics and periodic checkpoints.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::Device;
use learner::history::TokenStream;
use learner::{Adam, AdamParams, HistoryStore, RecurrentStore, RolloutStorage, gradient_flow, ppo_update};
use policy::checkpoint::{MODEL_FORMAT_VERSION, ModelMeta, save_model};
use policy::{ActorCritic, ObsNormalizer};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use sim::obs::OBS_LAYOUT;
use sim::{EpisodeSummary, VecEnv};

use crate::agent::{HistoryTracker, RecurrentTracker, act, obs_input, values};
use crate::config::{ConfigArgs, RunConfig};

/// Arguments of `dynamite train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Run name (directory `runs/<name>`).
    #[arg(long, default_value = "train")]
    run: String,
    /// Continue the run from its latest checkpoint (weights, normalizer, optimizer moments, learning
    /// rate, iteration, env steps and RNG stream). The envs restart from fresh resets. The resolved
    /// configuration must equal the run's `config.toml`.
    #[arg(long)]
    resume: bool,
}

/// The training-state sidecar written next to every model file.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct TrainState {
    iteration: u64,
    env_steps: u64,
    learning_rate: f64,
    adam_step: u64,
    rng: ChaCha8Rng,
}

/// What a resumed run starts from.
struct Resume {
    model: ActorCritic,
    normalizer: ObsNormalizer,
    adam_tensors: std::collections::HashMap<String, candle_core::Tensor>,
    state: TrainState,
}

fn train_state_paths(stem: &Path) -> (PathBuf, PathBuf) {
    (
        stem.with_extension("train.safetensors"),
        stem.with_extension("train.json"),
    )
}

fn save_train_state(stem: &Path, adam: &Adam, state: &TrainState) -> anyhow::Result<()> {
    let (tensors, json) = train_state_paths(stem);
    let tmp = tensors.with_extension("tmp");
    candle_core::safetensors::save(&adam.state_tensors().into_iter().collect(), &tmp)?;
    std::fs::rename(&tmp, &tensors)?;
    let tmp = json.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec(state)?)?;
    std::fs::rename(&tmp, &json)?;
    Ok(())
}

/// The newest checkpoint of `dir` whose model and training state are both complete.
fn load_latest(dir: &Path, sim_id: &str) -> anyhow::Result<Resume> {
    let ckpt = dir.join("ckpt");
    let mut stems: Vec<PathBuf> = std::fs::read_dir(&ckpt)
        .with_context(|| format!("reading {}", ckpt.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.to_string_lossy().ends_with(".train.json"))
        .map(|p| PathBuf::from(p.to_string_lossy().trim_end_matches(".train.json").to_string()))
        .collect();
    stems.sort();
    let stem = stems
        .pop()
        .with_context(|| format!("no complete checkpoint in {}", ckpt.display()))?;
    let (model, meta) = policy::checkpoint::load_model(&stem, &obs_layout(), Some(sim_id), &Device::Cpu)?;
    let (tensors, json) = train_state_paths(&stem);
    let state: TrainState =
        serde_json::from_slice(&std::fs::read(&json)?).with_context(|| format!("{}", json.display()))?;
    if state.iteration != meta.policy_version {
        anyhow::bail!(
            "{}: training state is for iteration {}, weights for {}",
            stem.display(),
            state.iteration,
            meta.policy_version
        );
    }
    let adam_tensors = candle_core::safetensors::load(&tensors, &Device::Cpu)?;
    Ok(Resume {
        model,
        normalizer: meta.normalizer,
        adam_tensors,
        state,
    })
}

/// The observation layout names, as stored in checkpoints.
pub fn obs_layout() -> Vec<String> {
    OBS_LAYOUT.iter().map(|(n, _)| n.to_string()).collect()
}

/// The simulation identity stored in checkpoints.
pub fn sim_identity(args: &ConfigArgs) -> String {
    format!("{}/{}/{}", args.task, args.gains, args.rewards)
}

/// Episode statistics of one iteration.
#[derive(Debug, Default)]
struct EpisodeAgg {
    n: usize,
    ret: f64,
    len: f64,
    timeouts: usize,
    track_xy: f64,
    track_n: usize,
    terms: std::collections::BTreeMap<String, f64>,
}

impl EpisodeAgg {
    fn add(&mut self, ep: &EpisodeSummary) {
        self.n += 1;
        self.ret += ep.total_reward as f64;
        self.len += ep.length as f64;
        self.timeouts += usize::from(!ep.reason.is_termination());
        if ep.tracking_error_xy.is_finite() {
            self.track_xy += ep.tracking_error_xy as f64;
            self.track_n += 1;
        }
        for (name, v) in &ep.terms {
            *self.terms.entry(name.clone()).or_default() += *v as f64;
        }
    }

    fn to_json(&self) -> serde_json::Value {
        let n = self.n.max(1) as f64;
        let terms: serde_json::Map<String, serde_json::Value> =
            self.terms.iter().map(|(k, v)| (k.clone(), json!(v / n))).collect();
        json!({
            "episodes": self.n,
            "return": if self.n > 0 { json!(self.ret / n) } else { json!(null) },
            "length": if self.n > 0 { json!(self.len / n) } else { json!(null) },
            "timeout_fraction": if self.n > 0 { json!(self.timeouts as f64 / n) } else { json!(null) },
            "tracking_error_xy": if self.track_n > 0 { json!(self.track_xy / self.track_n as f64) } else { json!(null) },
            "terms": terms,
        })
    }
}

/// Values of the final observations of time-outs (with their histories for history models).
fn timeout_values(
    model: &ActorCritic,
    normalizer: &ObsNormalizer,
    tracker: Option<&HistoryTracker>,
    recurrent: Option<&RecurrentTracker>,
    storage: &RolloutStorage,
    timeouts: &[(usize, Vec<f32>)],
    actions: &[f32],
) -> anyhow::Result<Vec<f32>> {
    if timeouts.is_empty() {
        return Ok(Vec::new());
    }
    if let Some(r) = recurrent {
        // One more step from the state after this step, with the final observation and the
        // episode's last action.
        let ad = sim::ACT_DIM;
        let rows: Vec<_> = timeouts
            .iter()
            .map(|(e, o)| (*e, o.as_slice(), &actions[e * ad..(e + 1) * ad], false))
            .collect();
        return values(model, &r.step_input(&rows, normalizer)?);
    }
    match (tracker, &storage.history) {
        (Some(h), Some(store)) => {
            let ad = sim::ACT_DIM;
            // The final token pairs the final observation with the last action of the episode.
            let extra: Vec<_> = timeouts
                .iter()
                .map(|(e, o)| (*e, o.clone(), actions[e * ad..(e + 1) * ad].to_vec(), false))
                .collect();
            values(model, &h.peek_windows(&store.streams, &extra, normalizer)?)
        }
        _ => {
            let raw: Vec<f32> = timeouts.iter().flat_map(|(_, o)| o.iter().copied()).collect();
            values(model, &obs_input(&raw, normalizer)?)
        }
    }
}

/// Runs training.
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = args.config.resolve_run()?;
    let dir = PathBuf::from("runs").join(&args.run);
    let sim_id = sim_identity(&args.config);
    let resume = if args.resume {
        let saved = std::fs::read_to_string(dir.join("config.toml")).context("reading the run's config.toml")?;
        // A resumed run may be given more iterations or minutes; everything else must match.
        let mut budget_free = cfg.clone();
        let saved_cfg: toml::Table = saved.parse().context("parsing the run's config.toml")?;
        if let Some(train) = saved_cfg.get("train").and_then(|t| t.as_table()) {
            budget_free.train.iterations = train.get("iterations").and_then(|v| v.as_integer()).unwrap_or(0) as u64;
            budget_free.train.minutes = train.get("minutes").and_then(|v| v.as_float()).unwrap_or(0.0);
        }
        if saved != budget_free.to_toml()? {
            anyhow::bail!(
                "the resolved configuration differs from {}/config.toml; pass the run's flags",
                dir.display()
            );
        }
        Some(load_latest(&dir, &sim_id)?)
    } else {
        std::fs::create_dir_all(dir.join("ckpt")).with_context(|| format!("creating {}", dir.display()))?;
        std::fs::write(dir.join("config.toml"), cfg.to_toml()?).context("writing config.toml")?;
        None
    };
    train(&cfg, &dir, &sim_id, resume)
}

fn train(cfg: &RunConfig, dir: &Path, sim_id: &str, resume: Option<Resume>) -> anyhow::Result<()> {
    let (ppo, n_envs, horizon) = (&cfg.ppo, cfg.ppo.n_envs, cfg.ppo.rollout_len);
    let seed = cfg.train.seed;
    let mut venv = VecEnv::new(cfg.sim.clone(), n_envs, seed, 0, cfg.train.sim_threads)?;
    let device = Device::Cpu;
    let (model, mut normalizer, mut rng, mut lr, first_iteration, mut env_steps, mut adam) = match resume {
        None => {
            let model = ActorCritic::new(&cfg.model, seed, &device)?;
            let adam = Adam::new(model.named_vars(), AdamParams::default())?;
            let rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_EED0_FAC7);
            (
                model,
                ObsNormalizer::new(sim::OBS_DIM),
                rng,
                ppo.learning_rate,
                1,
                0,
                adam,
            )
        }
        Some(r) => {
            let mut adam = Adam::new(r.model.named_vars(), AdamParams::default())?;
            adam.load_state(&r.adam_tensors, r.state.adam_step)?;
            let s = r.state;
            (
                r.model,
                r.normalizer,
                s.rng,
                s.learning_rate,
                s.iteration + 1,
                s.env_steps,
                adam,
            )
        }
    };
    // The normalizer starts as the identity and learns from each iteration's raw observations
    // after that iteration: stats from the reset states alone (zero joint velocities) would
    // blow up the inputs of the first rollout.
    let mut obs = venv.observations();
    // A resumed run appends to the metrics of the iterations before it.
    let metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(first_iteration > 1)
        .write(true)
        .truncate(first_iteration == 1)
        .open(dir.join("metrics.jsonl"))?;
    let mut metrics = std::io::BufWriter::new(metrics_file);
    let bar = indicatif::ProgressBar::new(cfg.train.iterations);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let mut tracker = cfg
        .model
        .uses_history()
        .then(|| HistoryTracker::new(cfg.model.history_len, n_envs));
    let mut prefixes: Vec<TokenStream> = vec![TokenStream::default(); n_envs];
    let mut recurrent = cfg
        .model
        .is_recurrent()
        .then(|| RecurrentTracker::new(cfg.model.d_model, n_envs));
    bar.set_position(first_iteration - 1);
    for iteration in first_iteration..=cfg.train.iterations {
        let frozen = normalizer.clone();
        let t_iter = Instant::now();
        let (mut t_sim, mut t_inf) = (0.0f64, 0.0f64);
        let mut storage = RolloutStorage::new(horizon, n_envs, sim::OBS_DIM, sim::ACT_DIM);
        if let Some(h) = &tracker {
            storage.history = Some(HistoryStore::new(h.l, std::mem::take(&mut prefixes)));
        }
        if let Some(r) = &recurrent {
            storage.recurrent = Some(RecurrentStore {
                hidden: r.hidden,
                h0: r.h.clone(),
                c0: r.c.clone(),
                prev_act: Vec::new(),
                first: Vec::new(),
            });
        }
        let want_targets = model.config().kind == policy::ModelKind::Dynamite;
        let mut targets = Vec::new();
        let mut target_mask = Vec::new();
        let mut agg = EpisodeAgg::default();
        for _ in 0..horizon {
            let t0 = Instant::now();
            let input = match (&tracker, &mut storage.history, &recurrent, &mut storage.recurrent) {
                (Some(h), Some(store), _, _) => h.push_and_window(&mut store.streams, &obs, &frozen)?,
                (_, _, Some(r), Some(store)) => {
                    store.prev_act.extend_from_slice(&r.prev_act);
                    store.first.extend_from_slice(&r.first);
                    r.input(&obs, &frozen)?
                }
                _ => obs_input(&obs, &frozen)?,
            };
            let mut acted = act(&model, &input, Some(&mut rng))?;
            if let Some(r) = &mut recurrent {
                r.set_state(acted.state.take());
            }
            t_inf += t0.elapsed().as_secs_f64();
            if want_targets {
                let (t, m) = venv.normalized_factor_targets();
                targets.extend(t);
                target_mask = m.iter().map(|&b| f32::from(u8::from(b))).collect();
            }
            let t0 = Instant::now();
            let step = venv.step(&acted.actions);
            t_sim += t0.elapsed().as_secs_f64();
            storage.push_step(&obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
            let t0 = Instant::now();
            let timeouts: Vec<(usize, Vec<f32>)> = step
                .final_obs
                .iter()
                .filter(|(i, _)| step.truncated[*i] && !step.terminated[*i])
                .map(|(i, o)| (*i, o.to_vec()))
                .collect();
            let final_values = timeout_values(
                &model,
                &frozen,
                tracker.as_ref(),
                recurrent.as_ref(),
                &storage,
                &timeouts,
                &acted.actions,
            )?;
            t_inf += t0.elapsed().as_secs_f64();
            for i in 0..n_envs {
                let tv = timeouts
                    .iter()
                    .position(|(j, _)| *j == i)
                    .map(|k| final_values[k])
                    .unwrap_or(0.0);
                storage.set_outcome(i, step.rewards[i], step.terminated[i], step.truncated[i], tv);
            }
            let ended: Vec<bool> = (0..n_envs).map(|i| step.terminated[i] || step.truncated[i]).collect();
            if let Some(h) = &mut tracker {
                h.after_step(&acted.actions, &ended);
            }
            if let Some(r) = &mut recurrent {
                r.after_step(&acted.actions, &ended);
            }
            for (_, ep) in &step.episodes {
                agg.add(ep);
            }
            obs = step.obs;
        }
        if want_targets {
            storage.targets = Some((targets, target_mask));
        }
        env_steps += (horizon * n_envs) as u64;
        let t0 = Instant::now();
        let last_values = match (&tracker, &storage.history) {
            _ if recurrent.is_some() => {
                let r = recurrent.as_ref().expect("checked just above");
                values(&model, &r.input(&obs, &frozen)?)?
            }
            (Some(h), Some(store)) => {
                let (od, ad) = (sim::OBS_DIM, sim::ACT_DIM);
                let next: Vec<_> = (0..n_envs)
                    .map(|e| {
                        (
                            e,
                            obs[e * od..(e + 1) * od].to_vec(),
                            h.prev_act[e * ad..(e + 1) * ad].to_vec(),
                            h.first[e],
                        )
                    })
                    .collect();
                values(&model, &h.peek_windows(&store.streams, &next, &frozen)?)?
            }
            _ => values(&model, &obs_input(&obs, &frozen)?)?,
        };
        if let (Some(h), Some(store)) = (&tracker, &storage.history) {
            prefixes = store
                .streams
                .iter()
                .map(|s| s.tail(h.l - 1, sim::OBS_DIM, sim::ACT_DIM))
                .collect();
        }
        let log_std: Vec<f32> = model.log_std().to_vec1()?;
        let batch = storage.to_batch(&frozen, &last_values, &log_std, ppo)?;
        let grad_flow =
            if want_targets && ppo.grad_flow_every > 0 && iteration % ppo.grad_flow_every == 1 % ppo.grad_flow_every {
                let rows = (batch.old_log_prob.dim(0)? / ppo.minibatches).max(1);
                let idx = candle_core::Tensor::arange(0u32, rows as u32, &device)?;
                let mb = learner::ppo::select(&batch, &idx)?;
                gradient_flow(&model, &mb, ppo, &cfg.model.factor_target_dims, "encoder.")?
            } else {
                Vec::new()
            };
        let stats = ppo_update(&model, &mut adam, &batch, ppo, lr, &mut rng)?;
        lr = stats.learning_rate;
        normalizer.update(&storage.obs);
        let t_update = t0.elapsed().as_secs_f64();
        let wall = t_iter.elapsed().as_secs_f64();
        let ep = agg.to_json();
        let line = json!({
            "iteration": iteration, "env_steps": env_steps, "wall_s": start.elapsed().as_secs_f64(),
            "env_steps_per_s": (horizon * n_envs) as f64 / wall,
            "time_sim_s": t_sim, "time_inference_s": t_inf, "time_update_s": t_update,
            "episode": ep, "loss": stats, "aux_targets": sim::dynamics::TARGET_NAMES, "gradient_flow": grad_flow, "action_std": log_std.iter().map(|l| l.exp()).sum::<f32>() / log_std.len() as f32,
            "diverged_total": venv.n_diverged(),
        });
        writeln!(metrics, "{line}")?;
        metrics.flush()?;
        bar.set_position(iteration);
        bar.set_message(format!(
            "ret {} len {} | {:.0} steps/s | kl {:.4} lr {:.1e}",
            ep["return"].as_f64().map(|v| format!("{v:.2}")).unwrap_or("-".into()),
            ep["length"].as_f64().map(|v| format!("{v:.0}")).unwrap_or("-".into()),
            (horizon * n_envs) as f64 / wall,
            stats.kl,
            lr
        ));
        let out_of_time = cfg.train.minutes > 0.0 && start.elapsed().as_secs_f64() > cfg.train.minutes * 60.0;
        if iteration % cfg.train.checkpoint_every == 0 || iteration == cfg.train.iterations || out_of_time {
            let meta = ModelMeta {
                format_version: MODEL_FORMAT_VERSION,
                policy_version: iteration,
                policy: cfg.model.clone(),
                normalizer: normalizer.clone(),
                obs_layout: obs_layout(),
                sim_preset: sim_id.to_string(),
            };
            let stem = dir.join("ckpt").join(format!("v{iteration:06}"));
            save_model(&stem, &model, &meta)?;
            let state = TrainState {
                iteration,
                env_steps,
                learning_rate: lr,
                adam_step: adam.step,
                rng: rng.clone(),
            };
            save_train_state(&stem, &adam, &state)?;
        }
        if out_of_time {
            break;
        }
    }
    bar.finish();
    Ok(())
}
