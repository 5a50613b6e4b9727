//! A rollout as a PPO batch: returns and advantages by GAE, and the update's tensors.

use candle_core::{Device, Result, Tensor};
use policy::ObsNormalizer;
use rollout::RolloutStorage;

use crate::gae::gae;
use crate::ppo::{PpoBatch, PpoConfig};

/// The PPO batch of a rollout: GAE per env column (bootstrapping the last step from
/// `last_values`), advantages normalized over the batch, and tensors for the update; the model
/// inputs are the rollout's own ([`RolloutStorage::inputs`]), the ones the actor acted on.
pub fn to_batch(
    storage: &RolloutStorage,
    normalizer: &ObsNormalizer,
    last_values: &[f32],
    log_std: &[f32],
    cfg: &PpoConfig,
) -> Result<PpoBatch> {
    let act_dim = storage.act_dim();
    let (t_len, n) = (storage.t, storage.n);
    let s = t_len * n;
    let mut adv = vec![0.0f32; s];
    let mut ret = vec![0.0f32; s];
    for env in 0..n {
        let col = |v: &[f32]| (0..t_len).map(|t| v[t * n + env]).collect::<Vec<f32>>();
        let colb = |v: &[bool]| (0..t_len).map(|t| v[t * n + env]).collect::<Vec<bool>>();
        let values = col(&storage.values);
        let end = colb(&storage.episode_end);
        let next_values: Vec<f32> = (0..t_len)
            .map(|t| {
                if end[t] {
                    storage.timeout_values[t * n + env]
                } else if t + 1 < t_len {
                    values[t + 1]
                } else {
                    last_values[env]
                }
            })
            .collect();
        let (a, r) = gae(
            &col(&storage.rewards),
            &values,
            &next_values,
            &colb(&storage.terminated),
            &end,
            cfg.gamma,
            cfg.lambda,
        );
        for t in 0..t_len {
            adv[t * n + env] = a[t];
            ret[t * n + env] = r[t];
        }
    }
    let mean = adv.iter().sum::<f32>() / s as f32;
    let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / (s as f32 - 1.0).max(1.0)).sqrt();
    adv.iter_mut().for_each(|a| *a = (*a - mean) / (std + 1e-8));
    let dev = Device::Cpu;
    let input = storage.inputs(normalizer)?;
    let targets = match &storage.targets {
        Some((t, m)) => Some((
            Tensor::from_vec(t.clone(), (s, m.len()), &dev)?,
            Tensor::from_vec(m.clone(), m.len(), &dev)?,
        )),
        None => None,
    };
    Ok(PpoBatch {
        input,
        targets,
        actions: Tensor::from_vec(storage.actions.clone(), (s, act_dim), &dev)?,
        old_log_prob: Tensor::from_vec(storage.log_probs.clone(), s, &dev)?,
        old_values: Tensor::from_vec(storage.values.clone(), s, &dev)?,
        old_mean: Tensor::from_vec(storage.means.clone(), (s, act_dim), &dev)?,
        old_log_std: Tensor::from_vec(log_std.to_vec(), act_dim, &dev)?,
        advantages: Tensor::from_vec(adv, s, &dev)?,
        returns: Tensor::from_vec(ret, s, &dev)?,
    })
}
