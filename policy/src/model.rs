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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gaussian::log_prob;

    fn batch(b: usize, dim: usize, seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..b * dim).map(|_| rng.random_range(-2.0..2.0)).collect();
        Tensor::from_vec(v, (b, dim), &Device::Cpu).expect("shape matches")
    }

    fn scalar_loss(model: &ActorCritic, obs: &Tensor, act: &Tensor) -> Result<Tensor> {
        let out = model.forward(obs)?;
        let lp = log_prob(&out.mean, model.log_std(), act)?.mean_all()?;
        lp + out.value.sqr()?.mean_all()?
    }

    #[test]
    fn every_trainable_variable_receives_a_nonzero_gradient() -> Result<()> {
        let model = ActorCritic::new(&PolicyConfig::default(), 3, &Device::Cpu)?;
        let (obs, act) = (batch(16, 48, 1), batch(16, 12, 2));
        let grads = scalar_loss(&model, &obs, &act)?.backward()?;
        for (name, var) in model.named_vars() {
            let g = grads.get(&var).unwrap_or_else(|| panic!("`{name}` got no gradient"));
            let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(norm > 0.0, "`{name}` has a zero gradient");
        }
        Ok(())
    }

    #[test]
    fn gradients_match_finite_differences() -> Result<()> {
        let cfg = PolicyConfig {
            hidden: vec![16, 8],
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 5, &Device::Cpu)?;
        let (obs, act) = (batch(8, 48, 3), batch(8, 12, 4));
        let grads = scalar_loss(&model, &obs, &act)?.backward()?;
        for (name, var) in model.named_vars() {
            let g: Vec<f32> = grads.get(&var).expect("gradient exists").flatten_all()?.to_vec1()?;
            let base: Vec<f32> = var.flatten_all()?.to_vec1()?;
            let i = g
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
                .map(|(i, _)| i)
                .unwrap_or(0);
            let eps = 1e-2f32;
            let eval = |delta: f32| -> Result<f32> {
                let mut p = base.clone();
                p[i] += delta;
                var.set(&Tensor::from_vec(p, var.dims(), &Device::Cpu)?)?;
                scalar_loss(&model, &obs, &act)?.to_scalar::<f32>()
            };
            let fd = (eval(eps)? - eval(-eps)?) / (2.0 * eps);
            var.set(&Tensor::from_vec(base, var.dims(), &Device::Cpu)?)?;
            assert!(
                (fd - g[i]).abs() <= 0.02 * g[i].abs().max(1e-2),
                "`{name}`[{i}]: autograd {} vs fd {fd}",
                g[i]
            );
        }
        Ok(())
    }

    #[test]
    fn same_seed_gives_the_same_initial_weights_and_small_action_means() -> Result<()> {
        let a = ActorCritic::new(&PolicyConfig::default(), 9, &Device::Cpu)?;
        let b = ActorCritic::new(&PolicyConfig::default(), 9, &Device::Cpu)?;
        for ((na, va), (_, vb)) in a.named_vars().iter().zip(b.named_vars()) {
            let (x, y): (Vec<f32>, Vec<f32>) = (va.flatten_all()?.to_vec1()?, vb.flatten_all()?.to_vec1()?);
            assert_eq!(x, y, "{na}");
        }
        let mean = a
            .forward(&batch(32, 48, 7))?
            .mean
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(mean < 0.1, "output gain keeps initial means small: {mean}");
        Ok(())
    }
}
