//! The actor-critic models and their configuration. Parameter names (the `VarBuilder` paths)
//! are the safetensors keys.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{Module, VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::mlp::MlpStack;

/// Which encoder a policy uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Feed-forward over the current observation.
    Mlp,
}

/// Model hyperparameters (stored with every checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    /// Encoder.
    pub kind: ModelKind,
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// Hidden sizes of the policy and value MLPs.
    pub hidden: Vec<usize>,
    /// Initial log standard deviation of the action distribution.
    pub init_log_std: f32,
    /// Gain applied to the action-mean output layer at initialization.
    pub output_gain: f32,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            kind: ModelKind::Mlp,
            obs_dim: 48,
            act_dim: 12,
            hidden: vec![256, 256, 128],
            init_log_std: 0.0,
            output_gain: 0.01,
        }
    }
}

/// What a forward pass produces for a batch.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// Action means `[B, A]`.
    pub mean: Tensor,
    /// Values `[B]`.
    pub value: Tensor,
}

/// An actor-critic with a Gaussian head and a learned state-independent log-std.
pub struct ActorCritic {
    cfg: PolicyConfig,
    varmap: VarMap,
    actor: MlpStack,
    critic: MlpStack,
    log_std: Var,
}

impl std::fmt::Debug for ActorCritic {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActorCritic")
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl ActorCritic {
    /// A freshly initialized model; every weight is drawn from a ChaCha stream seeded by `seed`.
    pub fn new(cfg: &PolicyConfig, seed: u64, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let actor = MlpStack::new(cfg.obs_dim, &cfg.hidden, cfg.act_dim, vb.pp("actor"))?;
        let critic = MlpStack::new(cfg.obs_dim, &cfg.hidden, 1, vb.pp("critic"))?;
        let log_std_init = candle_nn::Init::Const(cfg.init_log_std as f64);
        vb.get_with_hints(cfg.act_dim, "log_std", log_std_init)?;
        seeded_init(&varmap, seed, device)?;
        // Small initial action means: the policy starts close to the default pose.
        let out = var_named(&varmap, &format!("actor.{}.weight", cfg.hidden.len()))?;
        out.set(&(out.as_tensor() * cfg.output_gain as f64)?)?;
        let log_std = var_named(&varmap, "log_std")?;
        Ok(Self {
            cfg: cfg.clone(),
            varmap,
            actor,
            critic,
            log_std,
        })
    }

    /// The model's configuration.
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// All trainable variables, sorted by name.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        find_var(&self.varmap, "")
    }

    /// The variable map (for saving and loading).
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// Log-std `[A]`.
    pub fn log_std(&self) -> &Tensor {
        self.log_std.as_tensor()
    }

    /// Forward pass over normalized observations `[B, obs_dim]`.
    pub fn forward(&self, obs: &Tensor) -> Result<PolicyOutput> {
        let mean = self.actor.forward(obs)?;
        let value = self.critic.forward(obs)?.squeeze(1)?;
        Ok(PolicyOutput { mean, value })
    }
}

/// Variables whose name starts with `prefix`, sorted by name.
fn find_var(varmap: &VarMap, prefix: &str) -> Vec<(String, Var)> {
    let data = varmap.data().lock().expect("the var map lock is never poisoned");
    let mut vars: Vec<(String, Var)> = data
        .iter()
        .filter(|(k, _)| k.starts_with(prefix))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// The variable called `name`.
fn var_named(varmap: &VarMap, name: &str) -> Result<Var> {
    let data = varmap.data().lock().expect("the var map lock is never poisoned");
    data.get(name)
        .cloned()
        .ok_or_else(|| candle_core::Error::Msg(format!("no variable `{name}`")))
}

/// PyTorch's default `Linear` initialization, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and
/// biases, drawn in name order from a seeded stream (candle's CPU generator cannot be seeded).
fn seeded_init(varmap: &VarMap, seed: u64, device: &Device) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let vars = find_var(varmap, "");
    let fan_in_of = |name: &str| {
        let weight = name.replace(".bias", ".weight");
        vars.iter()
            .find(|(n, _)| *n == weight)
            .map(|(_, v)| v.dims()[v.dims().len() - 1])
    };
    for (name, var) in &vars {
        if name == "log_std" {
            continue;
        }
        let fan_in = if name.ends_with(".weight") {
            var.dims()[var.dims().len() - 1]
        } else {
            fan_in_of(name).unwrap_or(1)
        };
        let bound = 1.0 / (fan_in as f32).sqrt();
        let values: Vec<f32> = (0..var.elem_count()).map(|_| rng.random_range(-bound..bound)).collect();
        var.set(&Tensor::from_vec(values, var.dims(), device)?)?;
    }
    Ok(())
}
