//! PPO (rsl_rl's variant, which the Isaac Lab G1 task was tuned with): clipped surrogate,
//! clipped value loss, entropy bonus, adaptive learning rate on the analytic Gaussian KL,
//! global gradient-norm clipping.

use candle_core::{Device, Result, Tensor, Var};
use policy::gaussian::{entropy, kl, log_prob};
use policy::{ActorCritic, PolicyInput};
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::adam::Adam;

pub use spec::{LateEntropy, PpoConfig};

/// rsl_rl's adaptive schedule: KL above twice the target divides the rate by 1.5, below half
/// the target multiplies it by 1.5, within the bounds.
pub fn adapt_lr(lr: f64, kl: f64, cfg: &PpoConfig) -> f64 {
    if !cfg.adaptive_lr {
        return lr;
    }
    let [lo, hi] = cfg.lr_bounds;
    if kl > 2.0 * cfg.desired_kl {
        (lr / 1.5).max(lo)
    } else if kl < cfg.desired_kl / 2.0 && kl > 0.0 {
        (lr * 1.5).min(hi)
    } else {
        lr
    }
}

/// A flattened batch of samples, ready for minibatching.
#[derive(Debug, Clone)]
pub struct PpoBatch {
    /// Model inputs (normalized observations or history windows), `S` rows.
    pub input: PolicyInput,
    /// Actions `[S, act]`.
    pub actions: Tensor,
    /// Behaviour log-probs `[S]`.
    pub old_log_prob: Tensor,
    /// Behaviour values `[S]`.
    pub old_values: Tensor,
    /// Behaviour means `[S, act]`.
    pub old_mean: Tensor,
    /// Behaviour log-std `[act]`.
    pub old_log_std: Tensor,
    /// Advantages `[S]` (normalized by the caller).
    pub advantages: Tensor,
    /// Value targets `[S]`.
    pub returns: Tensor,
    /// Normalized factor targets `[S, n_targets]` and their mask `[n_targets]`.
    pub targets: Option<(Tensor, Tensor)>,
}

/// The loss terms of one minibatch.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// Total loss (differentiable).
    pub total: Tensor,
    /// Clipped surrogate loss.
    pub surrogate: f32,
    /// Value loss.
    pub value: f32,
    /// Entropy.
    pub entropy: f32,
    /// Mean analytic KL(old || new).
    pub kl: f32,
    /// Fraction of samples whose ratio was clipped.
    pub clip_fraction: f32,
    /// Auxiliary loss per target (0 where masked), if the model predicts targets.
    pub aux_per_target: Option<Vec<f32>>,
}

/// The clipped surrogate loss, -mean(min(r A, clip(r, 1 - c, 1 + c) A)).
pub fn clipped_surrogate(ratio: &Tensor, advantages: &Tensor, clip: f32) -> Result<Tensor> {
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip)?;
    ratio
        .mul(advantages)?
        .minimum(&clipped.mul(advantages)?)?
        .mean_all()?
        .neg()
}

/// The value loss: mean squared error to the returns, or with `clip`, the elementwise maximum
/// of that and the error of the value clipped to +-clip around the behaviour value.
pub fn value_loss(values: &Tensor, old_values: &Tensor, returns: &Tensor, clip: Option<f32>) -> Result<Tensor> {
    let err = (values - returns)?.sqr()?;
    match clip {
        Some(c) => {
            let v_clipped = (old_values + (values - old_values)?.clamp(-c, c)?)?;
            err.maximum(&(v_clipped - returns)?.sqr()?)?.mean_all()
        }
        None => err.mean_all(),
    }
}

/// PPO loss on a minibatch.
pub fn ppo_loss(model: &ActorCritic, mb: &PpoBatch, cfg: &PpoConfig) -> Result<LossTerms> {
    let out = model.forward_input(&mb.input)?;
    let log_std = model.log_std();
    let new_logp = log_prob(&out.mean, log_std, &mb.actions)?;
    let ratio = (new_logp - &mb.old_log_prob)?.exp()?;
    let surr = clipped_surrogate(&ratio, &mb.advantages, cfg.clip)?;
    let value_loss = value_loss(
        &out.value,
        &mb.old_values,
        &mb.returns,
        cfg.clip_value.then_some(cfg.clip),
    )?;
    let ent = entropy(log_std)?;
    let mut total = ((&surr + (&value_loss * cfg.value_coef as f64)?)? - (&ent * cfg.entropy_coef as f64)?)?;
    let mut aux_per_target = None;
    if let (Some(pred), Some((targets, mask))) = (&out.aux, &mb.targets) {
        let per_target = (pred - targets)?.sqr()?.mean(0)?.broadcast_mul(mask)?;
        let n_active = mask.sum_all()?.to_scalar::<f32>()?.max(1.0);
        let aux = (per_target.sum_all()? / n_active as f64)?;
        total = (total + (aux * cfg.aux_weight as f64)?)?;
        aux_per_target = Some(per_target.to_vec1()?);
    }
    let kl_mean = kl(&mb.old_mean, &mb.old_log_std, &out.mean.detach(), &log_std.detach())?.mean_all()?;
    let ratio_v = ratio.detach().to_vec1::<f32>()?;
    let n_clipped = ratio_v.iter().filter(|r| (**r - 1.0).abs() > cfg.clip).count();
    Ok(LossTerms {
        surrogate: surr.to_scalar()?,
        value: value_loss.to_scalar()?,
        entropy: ent.to_scalar()?,
        kl: kl_mean.to_scalar()?,
        clip_fraction: n_clipped as f32 / ratio_v.len().max(1) as f32,
        aux_per_target,
        total,
    })
}

/// Means of the loss terms over an update, and the final learning rate.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct UpdateStats {
    /// Mean surrogate loss.
    pub surrogate: f32,
    /// Mean value loss.
    pub value: f32,
    /// Entropy.
    pub entropy: f32,
    /// Mean KL.
    pub kl: f32,
    /// Mean clip fraction.
    pub clip_fraction: f32,
    /// Mean gradient norm before clipping.
    pub grad_norm: f32,
    /// Learning rate after the update.
    pub learning_rate: f64,
    /// The entropy coefficient of the update (lines before it was recorded lack it).
    pub entropy_coef: f32,
    /// Mean auxiliary loss per target (empty without a factor latent).
    pub aux_per_target: Vec<f32>,
    /// Minibatches whose loss or gradient was not finite: skipped, the weights, the optimizer
    /// and the learning rate left as they were (the means above leave them out).
    #[serde(skip_serializing_if = "is_zero")]
    pub skipped_nonfinite: u32,
}

fn is_zero(n: &u32) -> bool {
    *n == 0
}

/// Runs the epochs x minibatches of one PPO update; returns the stats and the new learning rate.
/// A minibatch with a non-finite loss or gradient norm is skipped and counted, so that one bad
/// batch (a diverged reward, a poisoned chunk) cannot turn the weights into NaN.
pub fn ppo_update(
    model: &ActorCritic,
    adam: &mut Adam,
    batch: &PpoBatch,
    cfg: &PpoConfig,
    mut lr: f64,
    rng: &mut impl rand::Rng,
) -> Result<UpdateStats> {
    let n = batch.old_log_prob.dim(0)?;
    let mut stats = UpdateStats::default();
    let mut count = 0.0f32;
    // Recurrent batches are split by env (whole sequences); the others by sample.
    let n_seq = match &batch.input {
        PolicyInput::Sequence { obs, .. } => Some(obs.dim(0)?),
        _ => None,
    };
    for _ in 0..cfg.epochs {
        let units = n_seq.unwrap_or(n);
        let mut perm: Vec<u32> = (0..units as u32).collect();
        perm.shuffle(rng);
        let unit_mb = units / cfg.minibatches;
        for chunk in perm.chunks_exact(unit_mb.max(1)) {
            let (shards, weights) = shard_minibatch(batch, chunk, cfg.grad_shards)?;
            let (terms, grads) = sharded_gradients(model, adam.vars(), &shards, &weights, cfg)?;
            let norm = adam.grad_norm(&grads)?;
            let finite = [terms.surrogate, terms.value, terms.entropy]
                .iter()
                .all(|x| x.is_finite());
            if !finite || !norm.is_finite() {
                stats.skipped_nonfinite += 1;
                continue;
            }
            lr = adapt_lr(lr, terms.kl as f64, cfg);
            let scale = if norm > cfg.max_grad_norm {
                cfg.max_grad_norm / (norm + 1e-6)
            } else {
                1.0
            };
            adam.step(&grads, lr, scale)?;
            stats.surrogate += terms.surrogate;
            stats.value += terms.value;
            stats.entropy += terms.entropy;
            stats.kl += terms.kl;
            stats.clip_fraction += terms.clip_fraction;
            stats.grad_norm += norm as f32;
            if let Some(aux) = terms.aux_per_target {
                stats.aux_per_target.resize(aux.len(), 0.0);
                stats.aux_per_target.iter_mut().zip(aux).for_each(|(s, a)| *s += a);
            }
            count += 1.0;
        }
    }
    for v in [
        &mut stats.surrogate,
        &mut stats.value,
        &mut stats.entropy,
        &mut stats.kl,
        &mut stats.clip_fraction,
        &mut stats.grad_norm,
    ] {
        *v /= count.max(1.0);
    }
    stats.aux_per_target.iter_mut().for_each(|a| *a /= count.max(1.0));
    stats.learning_rate = lr;
    stats.entropy_coef = cfg.entropy_coef;
    Ok(stats)
}

/// The units of a minibatch (sample rows, or whole env sequences of a recurrent batch) split into
/// at most `shards` consecutive shards, with each shard's fraction of the minibatch.
pub fn shard_minibatch(batch: &PpoBatch, units: &[u32], shards: usize) -> Result<(Vec<PpoBatch>, Vec<f64>)> {
    let n = batch.old_log_prob.dim(0)?;
    let n_seq = match &batch.input {
        PolicyInput::Sequence { obs, .. } => Some(obs.dim(0)?),
        _ => None,
    };
    let per_shard = units.len().div_ceil(shards.max(1)).max(1);
    let mut parts = Vec::new();
    let mut weights = Vec::new();
    for part in units.chunks(per_shard) {
        parts.push(match n_seq {
            Some(n_env) => select_sequences(batch, part, n / n_env, n_env)?,
            None => select(batch, &Tensor::from_slice(part, part.len(), &Device::Cpu)?)?,
        });
        weights.push(part.len() as f64 / units.len() as f64);
    }
    Ok((parts, weights))
}

/// The loss terms and gradients of a minibatch given as shards: each shard's loss and backward
/// pass run on their own thread, then the terms and the gradients of `vars` are averaged with
/// `weights` (the shards' fractions of the minibatch), which is the gradient of the whole
/// minibatch's mean loss. The shards are combined in order, so the result is deterministic.
pub fn sharded_gradients(
    model: &ActorCritic,
    vars: &[(String, Var)],
    shards: &[PpoBatch],
    weights: &[f64],
    cfg: &PpoConfig,
) -> Result<(LossTerms, candle_core::backprop::GradStore)> {
    let one = |mb: &PpoBatch| -> Result<_> {
        let terms = ppo_loss(model, mb, cfg)?;
        let grads = terms.total.backward()?;
        Ok((terms, grads))
    };
    let mut results: Vec<(LossTerms, candle_core::backprop::GradStore)> = if shards.len() == 1 {
        vec![one(&shards[0])?]
    } else {
        std::thread::scope(|scope| {
            let handles: Vec<_> = shards.iter().map(|mb| scope.spawn(move || one(mb))).collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(candle_core::Error::Msg("a gradient shard panicked".into())))
                })
                .collect::<Result<Vec<_>>>()
        })?
    };
    if results.len() == 1 {
        return results.pop().ok_or_else(|| candle_core::Error::Msg("no shard".into()));
    }
    let mut combined = results[0].0.clone();
    let avg = |f: &dyn Fn(&LossTerms) -> f32| -> f32 {
        results
            .iter()
            .zip(weights)
            .map(|((t, _), w)| f(t) as f64 * w)
            .sum::<f64>() as f32
    };
    combined.surrogate = avg(&|t| t.surrogate);
    combined.value = avg(&|t| t.value);
    combined.entropy = avg(&|t| t.entropy);
    combined.kl = avg(&|t| t.kl);
    combined.clip_fraction = avg(&|t| t.clip_fraction);
    if let Some(aux) = &mut combined.aux_per_target {
        for (k, a) in aux.iter_mut().enumerate() {
            *a = avg(&|t| t.aux_per_target.as_ref().map_or(0.0, |v| v[k]));
        }
    }
    let mut grads = results.remove(0).1;
    let first_weight = weights[0];
    for (_, var) in vars {
        let mut sum: Option<Tensor> = grads.get(var).map(|g| g * first_weight).transpose()?;
        for ((_, store), &w) in results.iter().zip(&weights[1..]) {
            if let Some(g) = store.get(var) {
                let g = (g * w)?;
                sum = Some(match sum {
                    Some(s) => (s + g)?,
                    None => g,
                });
            }
        }
        if let Some(s) = sum {
            grads.insert(var, s);
        }
    }
    Ok((combined, grads))
}

/// The sequences `envs` of a recurrent batch with `t_len` steps of `n_env` envs: inputs are
/// env-major, every other tensor is time-major (row `t * n_env + env`), and so are the outputs of
/// the selected sequences (row `t * envs.len() + j`).
fn select_sequences(b: &PpoBatch, envs: &[u32], t_len: usize, n_env: usize) -> Result<PpoBatch> {
    let device = Device::Cpu;
    let rows: Vec<u32> = (0..t_len)
        .flat_map(|t| envs.iter().map(move |&e| (t * n_env) as u32 + e))
        .collect();
    let row_idx = Tensor::from_slice(&rows, rows.len(), &device)?;
    let env_idx = Tensor::from_slice(envs, envs.len(), &device)?;
    let mut mb = select(
        &PpoBatch {
            input: PolicyInput::Obs(b.old_log_prob.clone()),
            ..b.clone()
        },
        &row_idx,
    )?;
    mb.input = match &b.input {
        seq @ PolicyInput::Sequence { .. } => seq.map_batch(|t| t.index_select(&env_idx, 0))?,
        other => other.clone(),
    };
    Ok(mb)
}

/// The rows `idx` of a batch.
pub fn select(b: &PpoBatch, idx: &Tensor) -> Result<PpoBatch> {
    let input = match &b.input {
        PolicyInput::Obs(obs) => PolicyInput::Obs(obs.index_select(idx, 0)?),
        PolicyInput::History { obs, prev_act, mask } => PolicyInput::History {
            obs: obs.index_select(idx, 0)?,
            prev_act: prev_act.index_select(idx, 0)?,
            mask: mask.index_select(idx, 0)?,
        },
        PolicyInput::Sequence { .. } => {
            return Err(candle_core::Error::Msg(
                "recurrent batches are selected by sequence".into(),
            ));
        }
    };
    Ok(PpoBatch {
        input,
        actions: b.actions.index_select(idx, 0)?,
        old_log_prob: b.old_log_prob.index_select(idx, 0)?,
        old_values: b.old_values.index_select(idx, 0)?,
        old_mean: b.old_mean.index_select(idx, 0)?,
        old_log_std: b.old_log_std.clone(),
        advantages: b.advantages.index_select(idx, 0)?,
        returns: b.returns.index_select(idx, 0)?,
        targets: match &b.targets {
            Some((t, m)) => Some((t.index_select(idx, 0)?, m.clone())),
            None => None,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn surrogate_and_value_losses_match_hand_computation() -> Result<()> {
        let dev = Device::Cpu;
        // ratios 1.5 (clipped to 1.2 for A>0), 0.5 (for A<0 the min picks 0.8 * -1), 1.0 and
        // 0.9 (inside the clip range).
        let ratio = Tensor::new(&[1.5f32, 0.5, 1.0, 0.9], &dev)?;
        let adv = Tensor::new(&[2.0f32, -1.0, 0.5, -2.0], &dev)?;
        // min terms: min(3, 2.4) = 2.4; min(-0.5, -0.8) = -0.8; 0.5; min(-1.8, -1.8) = -1.8
        let expected = -(2.4 - 0.8 + 0.5 - 1.8) / 4.0;
        let got = clipped_surrogate(&ratio, &adv, 0.2)?.to_scalar::<f32>()?;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
        let v = Tensor::new(&[1.0f32, 3.0], &dev)?;
        let v_old = Tensor::new(&[0.5f32, 3.1], &dev)?;
        let ret = Tensor::new(&[2.0f32, 2.0], &dev)?;
        // sample 0: err (1-2)^2 = 1, clipped v = 0.7 -> 1.69, max 1.69
        // sample 1: err 1, clipped v = 3.0 (dv -0.1 inside) -> 1, max 1
        let got = value_loss(&v, &v_old, &ret, Some(0.2))?.to_scalar::<f32>()?;
        assert!((got - (1.69 + 1.0) / 2.0).abs() < 1e-5, "{got}");
        let got = value_loss(&v, &v_old, &ret, None)?.to_scalar::<f32>()?;
        assert!((got - 1.0).abs() < 1e-6);
        Ok(())
    }

    #[test]
    fn a_learning_rate_outside_its_adaptive_bounds_is_a_config_error() {
        let above = PpoConfig {
            learning_rate: 1e-3,
            lr_bounds: [1e-5, 3e-4],
            ..PpoConfig::default()
        };
        let err = above.validate().expect_err("1e-3 above the 3e-4 bound");
        assert!(err.contains("ppo.learning_rate") && err.contains("lr_bounds"), "{err}");
        let inverted = PpoConfig {
            lr_bounds: [1e-2, 1e-5],
            ..PpoConfig::default()
        };
        assert!(
            inverted
                .validate()
                .expect_err("inverted bounds")
                .contains("ppo.lr_bounds")
        );
        // Without the adaptive schedule the bounds are not used.
        let fixed = PpoConfig {
            adaptive_lr: false,
            ..above
        };
        assert!(fixed.validate().is_ok());
        assert!(PpoConfig::default().validate().is_ok());
    }

    #[test]
    fn lr_rule_divides_multiplies_and_respects_bounds() {
        let cfg = PpoConfig::default();
        assert!((adapt_lr(1e-3, 0.03, &cfg) - 1e-3 / 1.5).abs() < 1e-12);
        assert!((adapt_lr(1e-3, 0.001, &cfg) - 1.5e-3).abs() < 1e-12);
        assert_eq!(adapt_lr(1e-3, 0.01, &cfg), 1e-3);
        assert_eq!(adapt_lr(1e-5, 1.0, &cfg), 1e-5);
        assert_eq!(adapt_lr(1e-2, 1e-6, &cfg), 1e-2);
    }
}

/// Gradient-flow diagnostics of one factor on the shared trunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GradientFlow {
    /// Factor index (latent order).
    pub factor: usize,
    /// Norm of the PPO-loss gradient on the trunk.
    pub ppo_norm: f32,
    /// Norm of this factor's auxiliary-loss gradient on the trunk.
    pub aux_norm: f32,
    /// Cosine similarity of the two gradients.
    pub cosine: f32,
}

/// Norms and cosine similarity between the PPO gradient and each factor's auxiliary gradient,
/// on the trunk parameters only (names starting with `trunk_prefix`). Changes no weights.
pub fn gradient_flow(
    model: &ActorCritic,
    mb: &PpoBatch,
    cfg: &PpoConfig,
    factor_targets: &[usize],
    trunk_prefix: &str,
) -> Result<Vec<GradientFlow>> {
    let Some((targets, mask)) = &mb.targets else {
        return Ok(Vec::new());
    };
    let trunk: Vec<Var> = model
        .named_vars()
        .into_iter()
        .filter(|(n, _)| n.starts_with(trunk_prefix))
        .map(|(_, v)| v)
        .collect();
    let flat = |grads: &candle_core::backprop::GradStore| -> Result<Vec<f32>> {
        let mut out = Vec::new();
        for v in &trunk {
            match grads.get(v) {
                Some(g) => out.extend(g.flatten_all()?.to_vec1::<f32>()?),
                None => out.extend(std::iter::repeat_n(0.0, v.elem_count())),
            }
        }
        Ok(out)
    };
    let pure = PpoBatch {
        targets: None,
        ..mb.clone()
    };
    let g_ppo = flat(&ppo_loss(model, &pure, cfg)?.total.backward()?)?;
    let pred = model
        .forward_input(&mb.input)?
        .aux
        .ok_or_else(|| candle_core::Error::Msg("model has no aux heads".into()))?;
    let norm = |g: &[f32]| g.iter().map(|x| x * x).sum::<f32>().sqrt();
    let mut res = Vec::new();
    let mut start = 0;
    for (factor, &n) in factor_targets.iter().enumerate() {
        let sq = (pred.narrow(1, start, n)? - targets.narrow(1, start, n)?)?
            .sqr()?
            .mean(0)?;
        let aux = sq.broadcast_mul(&mask.narrow(0, start, n)?)?.sum_all()?;
        start += n;
        let g_aux = flat(&aux.backward()?)?;
        let dot: f32 = g_ppo.iter().zip(&g_aux).map(|(a, b)| a * b).sum();
        let (na, nb) = (norm(&g_ppo), norm(&g_aux));
        res.push(GradientFlow {
            factor,
            ppo_norm: na,
            aux_norm: nb,
            cosine: if na * nb > 0.0 { dot / (na * nb) } else { 0.0 },
        });
    }
    Ok(res)
}
