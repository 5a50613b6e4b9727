//! A run's specification: the project's one configuration system, TOML presets layered over the defaults, then an
//! optional file, then `--set key=value` overrides, validated once at start-up.
//! Every role reads its sections of the same [`RunConfig`]: the simulation (`sim`), the model
//! (`policy`), PPO ([`PpoConfig`], here so that actors can read a run's configuration without
//! linking the learner), the training loop and the distributed services.
//!
//! Layer order: defaults, gains preset, rewards preset (replaces the whole `[rewards]` table,
//! since presets differ in which terms exist), task preset, `--config FILE`, `--set`. An
//! override of a key that does not exist is an error naming the keys that do.

use anyhow::{Context, bail};
use policy::PolicyConfig;
use serde::{Deserialize, Serialize};
use sim::SimConfig;
use toml::{Table, Value};

pub mod json;
mod ppo;

pub use ppo::{LateEntropy, PpoConfig};

/// The factor targets' names, in the order of DynaMITE's aux heads (the simulator's factor
/// contract, which `model.factor_target_dims` is checked against).
pub const FACTOR_TARGETS: [&str; sim::dynamics::N_TARGETS] = sim::dynamics::TARGET_NAMES;

/// The observation layout's slice names, as checkpoints record them.
pub fn obs_layout() -> Vec<String> {
    sim::obs::OBS_LAYOUT.iter().map(|(n, _)| n.to_string()).collect()
}

/// Training-loop settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Run seed (envs, policy initialization, sampling, minibatch order).
    pub seed: u64,
    /// PPO iterations (the run stops at this or at `minutes`, whichever comes first).
    pub iterations: u64,
    /// Wall-clock budget in minutes (0: none).
    pub minutes: f64,
    /// Threads stepping the simulation.
    pub sim_threads: usize,
    /// Save a checkpoint every this many iterations.
    pub checkpoint_every: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            iterations: 1500,
            minutes: 0.0,
            sim_threads: 2,
            checkpoint_every: 50,
        }
    }
}

impl TrainConfig {
    /// Checks the values, naming the key that is wrong.
    fn validate(&self) -> anyhow::Result<()> {
        if self.sim_threads == 0 || self.sim_threads > 1024 {
            bail!(
                "invalid config `train.sim_threads` = {}: allowed 1..=1024",
                self.sim_threads
            );
        }
        if self.iterations == 0 {
            bail!("invalid config `train.iterations` = 0: allowed >= 1");
        }
        if self.checkpoint_every == 0 {
            bail!("invalid config `train.checkpoint_every` = 0: allowed >= 1");
        }
        if !self.minutes.is_finite() || self.minutes < 0.0 {
            bail!(
                "invalid config `train.minutes` = {}: allowed a finite number >= 0 (0: no limit)",
                self.minutes
            );
        }
        Ok(())
    }
}

/// Settings of the distributed services (`learner`, `actor`, `evaluator`, `up`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistConfig {
    /// Envs per actor process (0: `ppo.n_envs`, one actor fills the batch).
    pub actor_envs: usize,
    /// 0: synchronous PPO (every sample of an update from the current weights); k >= 1: chunks
    /// up to k versions old are used (the ratio uses their stored behaviour log-probs).
    pub max_policy_lag: u64,
    /// An iteration proceeds with what arrived after this many seconds (counted).
    pub iteration_timeout_s: f64,
    /// Actor heartbeat period.
    pub heartbeat_s: f64,
    /// An actor that misses this many heartbeats is dropped from the iteration (counted).
    pub missed_heartbeats: u32,
    /// If chunks are missing after this many seconds, the weights are re-sent with a new round
    /// number so actors whose chunk was lost collect again. (In synchronous mode, once per iteration,
    /// they are also re-sent as soon as an actor's heartbeats have said for two periods that it sent a chunk
    /// of the current version that never came.)
    pub resend_after_s: f64,
    /// Largest message accepted, MiB.
    pub max_message_mib: f64,
    /// After the last iteration, how long the learner keeps serving checkpoints to an
    /// evaluator that has not reported the final version yet.
    pub linger_s: f64,
    /// Episodes per checkpoint in the evaluator's in-distribution evaluation.
    pub eval_episodes: usize,
    /// Threads of the evaluator's env batch.
    pub eval_threads: usize,
}

impl Default for DistConfig {
    fn default() -> Self {
        Self {
            actor_envs: 0,
            max_policy_lag: 0,
            iteration_timeout_s: 120.0,
            heartbeat_s: 1.0,
            missed_heartbeats: 5,
            resend_after_s: 30.0,
            max_message_mib: 256.0,
            linger_s: 600.0,
            eval_episodes: 16,
            eval_threads: 1,
        }
    }
}

impl DistConfig {
    fn validate(&self, n_envs: usize) -> anyhow::Result<()> {
        if self.actor_envs > n_envs {
            bail!(
                "invalid config `dist.actor_envs` = {}: allowed 0..={n_envs} (ppo.n_envs)",
                self.actor_envs
            );
        }
        for (name, v) in [
            ("iteration_timeout_s", self.iteration_timeout_s),
            ("heartbeat_s", self.heartbeat_s),
            ("resend_after_s", self.resend_after_s),
            ("max_message_mib", self.max_message_mib),
        ] {
            if !(v.is_finite() && v > 0.0) {
                bail!("invalid config `dist.{name}` = {v}: allowed > 0");
            }
        }
        if self.missed_heartbeats == 0 || self.eval_episodes == 0 || self.eval_threads == 0 {
            bail!(
                "invalid config: `dist.missed_heartbeats`, `dist.eval_episodes` and `dist.eval_threads` must be >= 1"
            );
        }
        Ok(())
    }

    /// Envs each actor runs.
    pub fn envs_per_actor(&self, n_envs: usize) -> usize {
        if self.actor_envs == 0 { n_envs } else { self.actor_envs }
    }
}

/// A run's whole configuration: the simulation, the model, PPO and the training loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// Simulation.
    pub sim: SimConfig,
    /// Model.
    pub model: PolicyConfig,
    /// PPO.
    pub ppo: PpoConfig,
    /// Training loop.
    pub train: TrainConfig,
    /// Distributed services.
    pub dist: DistConfig,
}

impl RunConfig {
    /// The whole config as one TOML document (what `config.toml` in a run directory holds).
    pub fn to_toml(&self) -> anyhow::Result<String> {
        let mut table = Table::try_from(&self.sim)?;
        table.insert("model".into(), Value::try_from(&self.model)?);
        table.insert("ppo".into(), Value::try_from(&self.ppo)?);
        table.insert("train".into(), Value::try_from(&self.train)?);
        table.insert("dist".into(), Value::try_from(&self.dist)?);
        Ok(toml::to_string_pretty(&table)?)
    }

    /// What defines the experiment's data (simulation, model, PPO) as TOML; its hash is the
    /// config hash every bus message carries. Budgets and service settings are left out so a
    /// learner resumed with a longer budget still accepts the running actors.
    pub fn identity_toml(&self) -> anyhow::Result<String> {
        let mut table = Table::try_from(&self.sim)?;
        table.insert("model".into(), Value::try_from(&self.model)?);
        table.insert("ppo".into(), Value::try_from(&self.ppo)?);
        Ok(toml::to_string_pretty(&table)?)
    }

    /// The config hash carried by every bus message of this run.
    pub fn config_hash(&self) -> anyhow::Result<u64> {
        Ok(proto::fnv1a64(self.identity_toml()?.as_bytes()))
    }

    /// What a service of run `run_id` accepts: its id, this config's hash, its size limit.
    pub fn expect(&self, run_id: &str) -> anyhow::Result<proto::validate::Expect> {
        Ok(proto::validate::Expect {
            run_id: run_id.to_string(),
            config_hash: self.config_hash()?,
            limits: self.limits(),
        })
    }

    /// The run's message size limit.
    pub fn limits(&self) -> proto::Limits {
        proto::Limits {
            max_message_bytes: (self.dist.max_message_mib * 1024.0 * 1024.0) as usize,
        }
    }

    /// Checks that a resumed run's resolved configuration equals the one it was started with,
    /// `dir/config.toml` as this build reads it (so a key added since, absent there, is its
    /// default, which is what the run had), budgets and the checkpoint cadence aside: a resumed
    /// run may be given more iterations or minutes, and checkpoints at other iterations, since
    /// saving one reads the training state and changes nothing in it.
    pub fn check_resume(&self, dir: &std::path::Path) -> anyhow::Result<()> {
        let path = dir.join("config.toml");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let saved = Self::from_toml(&text).with_context(|| format!("reading {}", path.display()))?;
        let mut budget_free = self.clone();
        budget_free.train.iterations = saved.train.iterations;
        budget_free.train.checkpoint_every = saved.train.checkpoint_every;
        budget_free.train.minutes = saved.train.minutes;
        let (saved, resolved) = (saved.to_toml()?, budget_free.to_toml()?);
        if saved != resolved {
            bail!(
                "the resolved configuration differs from {} ({}); pass the run's flags",
                path.display(),
                first_difference(&saved, &resolved)
            );
        }
        Ok(())
    }

    /// Parses and validates a resolved configuration document (a run's `config.toml`, or the
    /// one an actor receives from the learner).
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        Self::from_table(text.parse::<Table>().context("parsing the configuration")?)
    }

    fn from_table(mut table: Table) -> anyhow::Result<Self> {
        let take = |table: &mut Table, key: &str| table.remove(key).unwrap_or(Value::Table(Table::new()));
        let mut model: PolicyConfig = take(&mut table, "model")
            .try_into()
            .context("invalid configuration [model]")?;
        model.validate().map_err(anyhow::Error::msg)?;
        if model.uses_history() {
            // Recorded resolved, so that a run's config and checkpoints say what the heads read.
            model.heads = Some(model.head_input());
        }
        if model.is_recurrent() {
            model.forget_study_lstm_heads();
        } else {
            model.forget_study_head_layers();
        }
        let ppo: PpoConfig = take(&mut table, "ppo")
            .try_into()
            .context("invalid configuration [ppo]")?;
        let train: TrainConfig = take(&mut table, "train")
            .try_into()
            .context("invalid configuration [train]")?;
        let dist: DistConfig = take(&mut table, "dist")
            .try_into()
            .context("invalid configuration [dist]")?;
        let sim: SimConfig = Value::Table(table).try_into().context("invalid configuration")?;
        sim.validate()?;
        ppo.validate().map_err(anyhow::Error::msg)?;
        dist.validate(ppo.n_envs)?;
        train.validate()?;
        let need = memory_estimate_bytes(&model, &ppo);
        if need > MEMORY_BUDGET_BYTES {
            bail!(
                "invalid config: `ppo.n_envs` = {} x `ppo.rollout_len` = {} with this model would need ~{:.1} GiB \
                 of rollout storage and model state (budget {:.0} GiB)",
                ppo.n_envs,
                ppo.rollout_len,
                need / (1u64 << 30) as f64,
                MEMORY_BUDGET_BYTES / (1u64 << 30) as f64
            );
        }
        if model.obs_dim != sim::OBS_DIM || model.act_dim != sim::ACT_DIM {
            bail!(
                "invalid config `model.obs_dim`/`model.act_dim`: allowed {}/{}",
                sim::OBS_DIM,
                sim::ACT_DIM
            );
        }
        let contract: Vec<usize> = sim::dynamics::Factor::ALL.iter().map(|f| f.targets().len()).collect();
        if model.factor_target_dims != contract {
            bail!(
                "invalid config `model.factor_target_dims` = {:?}: allowed {contract:?} (the simulator's factor contract)",
                model.factor_target_dims
            );
        }
        Ok(RunConfig {
            sim,
            model,
            ppo,
            train,
            dist,
        })
    }
}

/// The run directory of run `name` under `runs_dir`. A run name is a name, never a path: ASCII
/// letters, digits, `-`, `_` and `.`, in `/`-separated parts (the study nests its runs as
/// `study-<preset>/<cell>`), no part empty, `.` or `..`, at most 200 bytes. Checked before
/// anything is created.
pub fn run_dir(runs_dir: &std::path::Path, name: &str) -> anyhow::Result<std::path::PathBuf> {
    let allowed = "letters, digits, `-`, `_`, `.` in `/`-separated parts, none empty, `.` or `..`";
    let ok_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.');
    let parts_ok = name
        .split('/')
        .all(|p| !p.is_empty() && p != "." && p != ".." && p.chars().all(ok_char));
    if name.is_empty() || name.len() > 200 || !parts_ok {
        bail!("invalid run name `{name}`: allowed {allowed} (a name, not a path)");
    }
    Ok(runs_dir.join(name))
}

/// Bytes of rollout storage and model state above which a configuration is refused.
pub const MEMORY_BUDGET_BYTES: f64 = 16.0 * (1u64 << 30) as f64;

/// A rough estimate of the bytes a run holds: its rollout storage (per env step the raw and
/// normalized observation, the history window of the attention models, actions, means,
/// log-probs, values, rewards and flags, in f32) and its model with gradients and Adam's two
/// moments (4 copies of the parameters).
pub fn memory_estimate_bytes(model: &PolicyConfig, ppo: &PpoConfig) -> f64 {
    let (obs, act) = (model.obs_dim as f64, model.act_dim as f64);
    let window = if model.uses_history() {
        model.history_len as f64 * (obs + act)
    } else {
        0.0
    };
    let per_step = 4.0 * (2.0 * obs + window + 3.0 * act + 8.0);
    let steps = ppo.n_envs as f64 * ppo.rollout_len as f64;
    let mlp = |input: f64, out: f64| -> f64 {
        let mut widths = vec![input];
        widths.extend(model.hidden.iter().map(|&h| h as f64));
        widths.push(out);
        widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    };
    let d = model.d_model as f64;
    let encoder = match model.kind {
        policy::ModelKind::Mlp => 0.0,
        policy::ModelKind::Lstm => 4.0 * d * (obs + d + 1.0),
        _ => model.n_layers as f64 * (4.0 * d * d + 2.0 * d * model.ff_dim as f64),
    };
    let params = encoder + mlp(obs + d, act) + mlp(obs + d, 1.0);
    steps * per_step + 4.0 * 4.0 * params
}

/// The study's four encoders (model presets).
pub const MAIN_MODELS: [&str; 4] = ["mlp", "lstm", "transformer", "dynamite"];
/// The study's ablations (model presets).
pub const ABLATIONS: [&str; 8] = [
    "no_aux",
    "no_latent",
    "single_latent",
    "aux_only",
    "depth_1",
    "depth_4",
    "seq_len_4",
    "seq_len_16",
];

/// Embedded preset files: (kind, name, text).
const PRESETS: &[(&str, &str, &str)] = &[
    ("gains", "train", include_str!("../../presets/gains/train.toml")),
    ("gains", "hold", include_str!("../../presets/gains/hold.toml")),
    (
        "rewards",
        "isaaclab",
        include_str!("../../presets/rewards/isaaclab.toml"),
    ),
    ("rewards", "unitree", include_str!("../../presets/rewards/unitree.toml")),
    ("tasks", "flat", include_str!("../../presets/tasks/flat.toml")),
    ("tasks", "push", include_str!("../../presets/tasks/push.toml")),
    (
        "tasks",
        "randomized",
        include_str!("../../presets/tasks/randomized.toml"),
    ),
    ("tasks", "terrain", include_str!("../../presets/tasks/terrain.toml")),
    ("models", "mlp", include_str!("../../presets/models/mlp.toml")),
    ("models", "lstm", include_str!("../../presets/models/lstm.toml")),
    (
        "models",
        "transformer",
        include_str!("../../presets/models/transformer.toml"),
    ),
    ("models", "dynamite", include_str!("../../presets/models/dynamite.toml")),
    ("models", "no_aux", include_str!("../../presets/models/no_aux.toml")),
    (
        "models",
        "no_latent",
        include_str!("../../presets/models/no_latent.toml"),
    ),
    (
        "models",
        "single_latent",
        include_str!("../../presets/models/single_latent.toml"),
    ),
    ("models", "aux_only", include_str!("../../presets/models/aux_only.toml")),
    ("models", "depth_1", include_str!("../../presets/models/depth_1.toml")),
    ("models", "depth_4", include_str!("../../presets/models/depth_4.toml")),
    (
        "models",
        "seq_len_4",
        include_str!("../../presets/models/seq_len_4.toml"),
    ),
    (
        "models",
        "seq_len_16",
        include_str!("../../presets/models/seq_len_16.toml"),
    ),
];

/// Which presets and overrides make up a run's configuration, in the order they are layered.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layers {
    /// Task preset (`flat`, `push`, `randomized`, `terrain`).
    pub task: String,
    /// Actuation preset (`train`, `hold`).
    pub gains: String,
    /// Reward preset (`isaaclab`, `unitree`).
    pub rewards: String,
    /// Model preset (an encoder or an ablation).
    pub model: String,
    /// A TOML file applied after the presets.
    pub config: Option<std::path::PathBuf>,
    /// `key=value` overrides, applied last.
    pub overrides: Vec<String>,
}

fn preset(kind: &str, name: &str) -> anyhow::Result<Table> {
    let text = PRESETS
        .iter()
        .find(|(k, n, _)| *k == kind && *n == name)
        .map(|(_, _, t)| *t)
        .with_context(|| format!("no {kind} preset `{name}`"))?;
    text.parse::<Table>().with_context(|| format!("{kind} preset `{name}`"))
}

/// The randomization ranges of the task preset `task` (e.g. `randomized`).
pub fn task_randomization(task: &str) -> anyhow::Result<sim::config::RandomizationConfig> {
    let cfg: SimConfig = Value::Table(preset("tasks", task)?)
        .try_into()
        .with_context(|| format!("task preset `{task}`"))?;
    Ok(cfg.task.randomization)
}

/// Recursively overlays `top` onto `base`.
fn merge(base: &mut Table, top: Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(Value::Table(b)), Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Optional sections are absent from a configuration that does not use them (so its text, and
/// the resumes of runs started before they existed, stay as they were); a `--set` of one of
/// their keys adds the section at its defaults first.
const OPTIONAL_SECTIONS: [(&str, SectionDefaults); 2] = [
    ("ppo.late_entropy", || Table::try_from(ppo::LateEntropy::default())),
    ("task.pushes.late", || {
        Table::try_from(sim::config::LatePushes::default())
    }),
];

/// An optional section's defaults as a TOML table.
type SectionDefaults = fn() -> Result<Table, toml::ser::Error>;

/// Adds the optional section `path` sets a key of, at its defaults, if it is not there yet.
fn add_optional_section(table: &mut Table, path: &str) -> anyhow::Result<()> {
    for (section, defaults) in OPTIONAL_SECTIONS {
        let sets_a_key = path
            .strip_prefix(section)
            .and_then(|rest| rest.strip_prefix('.'))
            .is_some_and(|key| !key.is_empty());
        if !sets_a_key {
            continue;
        }
        let (parents, name) = section.rsplit_once('.').expect("optional sections are nested");
        let mut node = &mut *table;
        for parent in parents.split('.') {
            match node.get_mut(parent) {
                Some(Value::Table(t)) => node = t,
                _ => return Ok(()),
            }
        }
        if !node.contains_key(name) {
            let defaults = defaults().with_context(|| format!("{section} defaults"))?;
            node.insert(name.into(), Value::Table(defaults));
        }
    }
    Ok(())
}

/// Where two configuration documents (as `to_toml` writes them) first differ: the table and, for
/// an element of an array written one per line, the key it belongs to, then both lines.
fn first_difference(saved: &str, resolved: &str) -> String {
    let (mut table, mut key) = ("(top)", "");
    let (mut a, mut b) = (saved.lines(), resolved.lines());
    loop {
        match (a.next(), b.next()) {
            (Some(x), Some(y)) if x == y => {
                if x.starts_with('[') {
                    (table, key) = (x, "");
                } else if let Some((k, _)) = x.split_once(" = ") {
                    key = k;
                }
            }
            (None, None) => return "they differ in line endings".into(),
            (x, y) => {
                let (x, y) = (x.unwrap_or("(end)"), y.unwrap_or("(end)"));
                let within = if x.contains(" = ") || key.is_empty() {
                    String::new()
                } else {
                    format!(", in `{key}`")
                };
                return format!("under `{table}`{within}: saved `{}`, resolved `{}`", x.trim(), y.trim());
            }
        }
    }
}

/// Keys a resolved configuration may lack (their absence is the default), which `--set` accepts
/// all the same: `model.heads` of the LSTM (and the MLP, which ignores it) and
/// `model.head_layers`, absent so that the configs of runs started before them stay as they were.
const OPTIONAL_KEYS: [&str; 2] = ["model.heads", "model.head_layers"];

/// Sets `path` (dotted) to `raw` (a TOML value, or a bare string) in `table`.
fn set_path(table: &mut Table, path: &str, raw: &str) -> anyhow::Result<()> {
    let value = match format!("v = {raw}").parse::<Table>() {
        Ok(mut t) => t.remove("v").unwrap_or(Value::String(raw.into())),
        Err(_) => Value::String(raw.into()),
    };
    let keys: Vec<&str> = path.split('.').collect();
    let mut node = table;
    for (i, key) in keys.iter().enumerate() {
        let last = i + 1 == keys.len();
        // Reward weights are a map: new terms may be added; everywhere else the key must exist.
        let open_map = keys.get(i.wrapping_sub(1)) == Some(&"weights");
        let optional = last && OPTIONAL_KEYS.contains(&path);
        if !node.contains_key(*key) && !open_map && !optional {
            let parent = keys[..i].join(".");
            let mut allowed: Vec<&str> = node.keys().map(String::as_str).collect();
            allowed.extend(
                OPTIONAL_KEYS
                    .iter()
                    .filter_map(|k| k.rsplit_once('.'))
                    .filter(|(p, name)| *p == parent && !node.contains_key(*name))
                    .map(|(_, name)| name),
            );
            allowed.sort_unstable();
            bail!("unknown config key `{path}`: `{key}` is not one of {allowed:?}");
        }
        if last {
            node.insert((*key).to_string(), value);
            return Ok(());
        }
        node = match node.get_mut(*key) {
            Some(Value::Table(t)) => t,
            _ => bail!("config key `{path}`: `{key}` is a value, not a table"),
        };
    }
    Ok(())
}

impl Layers {
    /// The simulation identity checkpoints carry: `task/gains/rewards`, e.g. `flat/train/isaaclab`.
    pub fn sim_identity(&self) -> String {
        format!("{}/{}/{}", self.task, self.gains, self.rewards)
    }

    /// Builds, validates and returns the resolved simulation configuration.
    pub fn resolve(&self) -> anyhow::Result<SimConfig> {
        Ok(self.resolve_run()?.sim)
    }

    /// Builds, validates and returns the resolved run configuration.
    pub fn resolve_run(&self) -> anyhow::Result<RunConfig> {
        let defaults = RunConfig {
            sim: SimConfig::default(),
            model: PolicyConfig::default(),
            ppo: PpoConfig::default(),
            train: TrainConfig::default(),
            dist: DistConfig::default(),
        };
        let mut table: Table = defaults.to_toml()?.parse().context("serializing defaults")?;
        merge(&mut table, preset("gains", &self.gains)?);
        let mut rewards = preset("rewards", &self.rewards)?;
        if let Some(r) = rewards.remove("rewards") {
            table.insert("rewards".into(), r);
        }
        merge(&mut table, preset("tasks", &self.task)?);
        merge(&mut table, preset("models", &self.model)?);
        if let Some(path) = &self.config {
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            merge(
                &mut table,
                text.parse::<Table>()
                    .with_context(|| format!("parsing {}", path.display()))?,
            );
        }
        for o in &self.overrides {
            let (k, v) = o
                .split_once('=')
                .with_context(|| format!("`--set {o}`: expected KEY=VALUE"))?;
            add_optional_section(&mut table, k.trim())?;
            set_path(&mut table, k.trim(), v.trim())?;
        }
        RunConfig::from_table(table)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(task: &str, overrides: &[&str]) -> Layers {
        Layers {
            task: task.into(),
            gains: "train".into(),
            rewards: "unitree".into(),
            model: "mlp".into(),
            config: None,
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn presets_and_overrides_layer_in_order() {
        let cfg = args(
            "randomized",
            &["task.randomization.friction=[0.2, 0.9]", "physics.solver_iterations=2"],
        )
        .resolve()
        .expect("valid");
        assert_eq!(cfg.task.randomization.friction, [0.2, 0.9]);
        assert_eq!(cfg.task.randomization.delay_steps, [0, 3]);
        assert_eq!(cfg.physics.solver_iterations, 2);
        assert_eq!(cfg.rewards.preset, "unitree");
        assert!(
            !cfg.rewards.weights.contains_key(&sim::reward::RewardTerm::FeetAirTime),
            "rewards replace whole"
        );
    }

    /// Every bad value of the limits table is refused at start-up with a message naming its
    /// key, for the model presets it applies to (never a panic, an allocation or a run that
    /// trains on NaN).
    #[test]
    fn out_of_range_values_are_refused_naming_the_key() {
        let cases: [(&str, &str, &str); 37] = [
            ("dynamite", "model.n_heads=0", "model.n_heads"),
            ("dynamite", "model.n_heads=3", "model.n_heads"),
            ("transformer", "model.history_len=0", "model.history_len"),
            ("dynamite", "model.d_model=0", "model.d_model"),
            ("dynamite", "model.ff_dim=0", "model.ff_dim"),
            ("dynamite", "model.n_layers=0", "model.n_layers"),
            ("dynamite", "model.head_hidden=0", "model.head_hidden"),
            (
                "dynamite",
                "model.factor_latent_dims=[4, 0, 6, 4, 4]",
                "model.factor_latent_dims[1]",
            ),
            (
                "dynamite",
                "model.factor_latent_dims=[4, 6]",
                "model.factor_latent_dims",
            ),
            ("mlp", "model.hidden=[0]", "model.hidden[0]"),
            ("mlp", "model.hidden=[]", "model.hidden"),
            ("mlp", "model.hidden=[1000000]", "model.hidden[0]"),
            ("lstm", "model.d_model=0", "model.d_model"),
            ("mlp", "model.init_log_std=nan", "model.init_log_std"),
            ("mlp", "ppo.learning_rate=inf", "ppo.learning_rate"),
            ("mlp", "ppo.learning_rate=0.0", "ppo.learning_rate"),
            ("mlp", "ppo.entropy_coef=nan", "ppo.entropy_coef"),
            ("mlp", "ppo.late_entropy.coef=-0.1", "ppo.late_entropy.coef"),
            ("mlp", "ppo.late_entropy.from_scale=1.5", "ppo.late_entropy.from_scale"),
            (
                "mlp",
                "task.pushes.late.magnitude=[2.0, 1.0]",
                "task.pushes.late.magnitude",
            ),
            (
                "mlp",
                "task.pushes.late.interval_s=[0.0, 1.0]",
                "task.pushes.late.interval_s",
            ),
            ("mlp", "ppo.value_coef=-1.0", "ppo.value_coef"),
            ("dynamite", "ppo.aux_weight=-0.1", "ppo.aux_weight"),
            ("mlp", "ppo.max_grad_norm=-1.0", "ppo.max_grad_norm"),
            ("mlp", "ppo.max_grad_norm=0.0", "ppo.max_grad_norm"),
            ("mlp", "ppo.desired_kl=0.0", "ppo.desired_kl"),
            ("mlp", "ppo.n_envs=0", "ppo.n_envs"),
            ("mlp", "ppo.n_envs=1000000000", "ppo.n_envs"),
            ("mlp", "ppo.rollout_len=100000000", "ppo.rollout_len"),
            ("mlp", "ppo.rollout_len=0", "ppo.rollout_len"),
            ("mlp", "ppo.epochs=0", "ppo.epochs"),
            ("dynamite", "model.history_len=16384", "ppo.n_envs"),
            ("mlp", "train.checkpoint_every=0", "train.checkpoint_every"),
            ("mlp", "train.iterations=0", "train.iterations"),
            ("mlp", "train.minutes=-1.0", "train.minutes"),
            ("mlp", "train.minutes=inf", "train.minutes"),
            ("mlp", "train.sim_threads=0", "train.sim_threads"),
        ];
        for (model, set, key) in cases {
            let mut layers = args("flat", &[set]);
            layers.model = model.into();
            let err = match layers.resolve_run() {
                Ok(_) => panic!("`{set}` ({model}) was accepted"),
                Err(e) => format!("{e:#}"),
            };
            assert!(err.contains(&format!("`{key}`")), "`{set}` ({model}): {err}");
        }
        // The defaults of every model preset stay within the limits and the memory budget.
        for model in ["mlp", "lstm", "transformer", "dynamite"] {
            let mut layers = args("flat", &["ppo.n_envs=4096"]);
            layers.model = model.into();
            let cfg = layers.resolve_run().expect("the paper preset's envs fit");
            assert!(memory_estimate_bytes(&cfg.model, &cfg.ppo) < MEMORY_BUDGET_BYTES);
        }
    }

    #[test]
    fn a_run_name_is_a_name_never_a_path() {
        let runs = std::path::Path::new("runs");
        assert_eq!(
            run_dir(runs, "gate-mlp_1.5").expect("a name"),
            runs.join("gate-mlp_1.5")
        );
        assert!(
            run_dir(runs, "study-pilot/randomized-mlp-s1").is_ok(),
            "the study nests its runs"
        );
        for bad in [
            "",
            "../x",
            "a/../../b",
            "/abs/path",
            "a//b",
            "a/",
            ".",
            "a b",
            "a\\b",
            "x\0",
        ] {
            let err = run_dir(runs, bad).expect_err(bad);
            assert!(format!("{err}").contains("a name, not a path"), "{bad}: {err}");
        }
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let err = args("flat", &["task.pushes.enabld=true"]).resolve().expect_err("typo");
        assert!(format!("{err:#}").contains("enabled"), "{err:#}");
        let err = args("flat", &["physics.solver_iterations=0"])
            .resolve()
            .expect_err("range");
        assert!(format!("{err:#}").contains("physics.solver_iterations") && format!("{err:#}").contains("1..=16"));
        let err = args("flat", &["task.name=\"moon\""]).resolve().expect_err("enum");
        assert!(format!("{err:#}").contains("flat"), "{err:#}");
    }

    /// An optional part of the configuration is absent from the text of a configuration that
    /// does not set it (so runs started before it still resume), present once `sets` set it,
    /// and read back as written. Returns the configuration with `sets`.
    fn written_only_when_set(model: &str, sets: &[&str], needle: &str) -> RunConfig {
        let resolve = |sets: &[&str]| {
            let mut layers = args("randomized", sets);
            layers.model = model.into();
            layers.resolve_run().expect("valid")
        };
        let plain = resolve(&[]).to_toml().expect("toml");
        assert!(!plain.contains(needle), "`{needle}` without {sets:?}: {plain}");
        let set = resolve(sets);
        let text = set.to_toml().expect("toml");
        assert!(text.contains(needle), "`{needle}` with {sets:?}: {text}");
        assert_eq!(RunConfig::from_toml(&text).expect("read back"), set);
        set
    }

    #[test]
    fn the_late_entropy_coefficient_applies_from_its_curriculum_scale_and_is_written_only_when_set() {
        let plain = args("randomized", &[]).resolve_run().expect("plain");
        assert_eq!(
            (plain.ppo.entropy_coef_at(0.0), plain.ppo.entropy_coef_at(1.0)),
            (0.01, 0.01)
        );
        let late = written_only_when_set("mlp", &["ppo.late_entropy.coef=0.002"], "late_entropy");
        assert_eq!(late.ppo.entropy_coef_at(0.89), 0.01);
        assert_eq!(late.ppo.entropy_coef_at(0.9), 0.002, "from_scale defaults to 0.9");
        assert_eq!(late.ppo.entropy_coef_at(1.0), 0.002);
    }

    #[test]
    fn late_pushes_apply_from_their_env_steps_and_are_written_only_when_set() {
        let plain = args("randomized", &[]).resolve_run().expect("plain");
        let pushes = &plain.sim.task.pushes;
        assert!(!pushes.late_at(0) && !pushes.late_at(u64::MAX));
        assert_eq!(pushes.ranges(true), (pushes.magnitude, pushes.interval_s));
        let late = written_only_when_set("mlp", &["task.pushes.late.from_env_steps=1000"], "[task.pushes.late]");
        let pushes = &late.sim.task.pushes;
        assert_eq!(
            (pushes.late_at(999), pushes.late_at(1000), pushes.late_at(1001)),
            (false, true, true)
        );
        assert_eq!(pushes.ranges(false), ([0.5, 2.0], [5.0, 10.0]), "the task's own regime");
        assert_eq!(
            pushes.ranges(true),
            ([0.5, 2.5], [2.5, 5.0]),
            "the late regime's defaults"
        );
    }

    /// A resumed run may change its budget and checkpoint cadence, nothing else.
    #[test]
    fn a_resume_accepts_another_budget_and_cadence_but_not_another_run() {
        let dir = std::env::temp_dir().join(format!("spec-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let started = args("randomized", &["train.iterations=100", "train.checkpoint_every=25"]);
        let text = started.resolve_run().expect("valid").to_toml().expect("toml");
        std::fs::write(dir.join("config.toml"), text).expect("write");
        let later = args(
            "randomized",
            &["train.iterations=3250", "train.checkpoint_every=20", "train.minutes=30"],
        );
        later
            .resolve_run()
            .expect("valid")
            .check_resume(&dir)
            .expect("budget and cadence are free");
        let other = args(
            "randomized",
            &["train.iterations=100", "train.checkpoint_every=25", "train.seed=2"],
        );
        let err = other
            .resolve_run()
            .expect("valid")
            .check_resume(&dir)
            .expect_err("another seed");
        let err = format!("{err:#}");
        assert!(
            err.contains("under `[train]`: saved `seed = 0`, resolved `seed = 2`"),
            "{err}"
        );
        let bounds = args("randomized", &["train.iterations=100", "ppo.lr_bounds=[1e-5, 2e-3]"]);
        let err = format!(
            "{:#}",
            bounds
                .resolve_run()
                .expect("valid")
                .check_resume(&dir)
                .expect_err("bounds")
        );
        assert!(
            err.contains("under `[ppo]`, in `lr_bounds`: saved `0.01,`, resolved `0.002,`"),
            "{err}"
        );
        // A config written before a key existed resumes: the key is its default, as the run had.
        let text = std::fs::read_to_string(dir.join("config.toml")).expect("read");
        assert!(text.contains("scale_pushes = false\n"), "{text}");
        std::fs::write(dir.join("config.toml"), text.replace("scale_pushes = false\n", "")).expect("write");
        later
            .resolve_run()
            .expect("valid")
            .check_resume(&dir)
            .expect("an older config");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// The LSTM preset's heads are the MLP's networks over `[o_t ; h_t]`; the study's heads (h_t
    /// through one layer of `head_hidden`) are the option that writes neither key, so the runs
    /// started before the keys existed resume with it.
    #[test]
    fn the_lstm_heads_are_the_mlps_networks_over_the_observation_and_the_studys_write_no_keys() {
        let lstm = |sets: &[&str]| {
            let mut layers = args("randomized", sets);
            layers.model = "lstm".into();
            layers.resolve_run()
        };
        let preset = lstm(&[]).expect("preset");
        assert_eq!(preset.model.head_input(), policy::HeadInput::ObsPooled);
        assert_eq!(preset.model.head_hidden_sizes(), [256, 256, 128]);
        let study = lstm(&["model.heads=pooled", "model.head_layers=[128]"]).expect("the study's heads");
        assert_eq!(study.model.head_input(), policy::HeadInput::Pooled);
        assert_eq!(study.model.head_hidden_sizes(), [128]);
        let text = study.to_toml().expect("toml");
        assert!(!text.contains("\nheads = ") && !text.contains("head_layers"), "{text}");
        assert_eq!(RunConfig::from_toml(&text).expect("read back"), study);
        let wider = lstm(&["model.heads=pooled", "model.head_layers=[256]"]).expect("valid");
        assert!(wider.to_toml().expect("toml").contains("head_layers = [256]"));
        let err = lstm(&["model.heads=obs_latent"]).expect_err("the LSTM has no latent");
        assert!(format!("{err:#}").contains("`model.heads`"), "{err:#}");
        // A typo of an optional key is told the optional keys too (the MLP's config has neither).
        let typo = args("randomized", &["model.head_layer=[64]"]).resolve_run();
        let err = format!("{:#}", typo.expect_err("typo"));
        assert!(err.contains("\"head_layers\"") && err.contains("\"heads\""), "{err}");
    }

    /// Every history preset's heads are the MLP's networks, the LSTM's rule; the study's one
    /// layer of `head_hidden` writes no `head_layers`, so the DynaMITE and Transformer runs started
    /// before the presets set it resume with `--set 'model.head_layers=[128]'`.
    #[test]
    fn the_history_presets_heads_are_the_mlps_networks_and_the_studys_write_no_key() {
        for name in [
            "transformer",
            "no_latent",
            "dynamite",
            "no_aux",
            "aux_only",
            "single_latent",
        ]
        .into_iter()
        .chain(["depth_1", "depth_4", "seq_len_4", "seq_len_16"])
        {
            let resolve = |sets: &[&str]| {
                let mut layers = args("randomized", sets);
                layers.model = name.into();
                layers.resolve_run()
            };
            let preset = resolve(&[]).expect("preset");
            assert_eq!(preset.model.head_hidden_sizes(), [256, 256, 128], "{name}");
            let study = resolve(&["model.head_layers=[128]"]).expect("the study's heads");
            assert_eq!(study.model.head_hidden_sizes(), [128], "{name}");
            let text = study.to_toml().expect("toml");
            assert!(!text.contains("head_layers"), "{name}: {text}");
            assert_eq!(RunConfig::from_toml(&text).expect("read back"), study, "{name}");
        }
    }

    #[test]
    fn every_preset_resolves() {
        for (kind, name, _) in PRESETS {
            let mut a = args("flat", &[]);
            match *kind {
                "gains" => a.gains = name.to_string(),
                "rewards" => a.rewards = name.to_string(),
                "models" => a.model = name.to_string(),
                _ => a.task = name.to_string(),
            }
            a.resolve().unwrap_or_else(|e| panic!("{kind}/{name}: {e:#}"));
        }
    }
}
