//! Acting with a policy on a batch of raw observations: normalize with the frozen
//! normalizer, forward, sample (or take the mean). Shared by training and evaluation so both
//! feed the model exactly the same inputs.

use candle_core::{Device, Tensor};
use policy::gaussian::log_prob;
use policy::{ActorCritic, ObsNormalizer};
use rand::Rng;
use rand_distr::StandardNormal;

/// What the policy did for a batch.
#[derive(Debug, Clone)]
pub struct Acted {
    /// Actions `[B * act]`.
    pub actions: Vec<f32>,
    /// Log-probs of the actions `[B]`.
    pub log_probs: Vec<f32>,
    /// Values `[B]`.
    pub values: Vec<f32>,
    /// Means `[B * act]`.
    pub means: Vec<f32>,
}

/// Normalized observations as a `[B, obs]` tensor.
pub fn obs_tensor(raw: &[f32], normalizer: &ObsNormalizer) -> anyhow::Result<Tensor> {
    let mut x = raw.to_vec();
    normalizer.normalize_slice(&mut x);
    let b = x.len() / normalizer.dim();
    Ok(Tensor::from_vec(x, (b, normalizer.dim()), &Device::Cpu)?)
}

/// Values of a batch of raw observations.
pub fn values(model: &ActorCritic, normalizer: &ObsNormalizer, raw: &[f32]) -> anyhow::Result<Vec<f32>> {
    if raw.is_empty() {
        return Ok(Vec::new());
    }
    Ok(model.forward(&obs_tensor(raw, normalizer)?)?.value.to_vec1()?)
}

/// Acts on `raw` observations; samples from the Gaussian with `rng`, or takes the mean.
pub fn act(
    model: &ActorCritic,
    normalizer: &ObsNormalizer,
    raw: &[f32],
    rng: Option<&mut rand_chacha::ChaCha8Rng>,
) -> anyhow::Result<Acted> {
    let out = model.forward(&obs_tensor(raw, normalizer)?)?;
    let mean = out.mean.detach();
    let means: Vec<f32> = mean.flatten_all()?.to_vec1()?;
    let std: Vec<f32> = model.log_std().exp()?.to_vec1()?;
    let act_dim = std.len();
    let actions: Vec<f32> = match rng {
        Some(rng) => means
            .iter()
            .enumerate()
            .map(|(i, m)| m + std[i % act_dim] * rng.sample::<f32, _>(StandardNormal))
            .collect(),
        None => means.clone(),
    };
    let a = Tensor::from_vec(actions.clone(), mean.dims(), &Device::Cpu)?;
    let log_probs = log_prob(&mean, &model.log_std().detach(), &a)?.to_vec1()?;
    Ok(Acted {
        actions,
        log_probs,
        values: out.value.to_vec1()?,
        means,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use learner::{PpoConfig, RolloutStorage};
    use policy::PolicyConfig;
    use rand::SeedableRng;

    /// The alignment invariant: the log-prob the update recomputes from stored raw observations
    /// equals the one recorded at act time, so the ratio is exactly 1 before the first step.
    #[test]
    fn update_time_log_probs_equal_act_time_log_probs() -> anyhow::Result<()> {
        let model = ActorCritic::new(&PolicyConfig::default(), 4, &Device::Cpu)?;
        let mut normalizer = ObsNormalizer::new(48);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let raw = |rng: &mut rand_chacha::ChaCha8Rng| -> Vec<f32> {
            (0..512 * 48).map(|_| rng.random_range(-3.0..3.0)).collect()
        };
        normalizer.update(&raw(&mut rng));
        let (t, n) = (6, 512);
        let mut storage = RolloutStorage::new(t, n, 48, 12);
        for _ in 0..t {
            let obs = raw(&mut rng);
            let acted = act(&model, &normalizer, &obs, Some(&mut rng))?;
            storage.push_step(&obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
            for i in 0..n {
                storage.set_outcome(i, 0.0, i % 7 == 0, false, 0.0);
            }
        }
        let log_std: Vec<f32> = model.log_std().to_vec1()?;
        let batch = storage.to_batch(&normalizer, &vec![0.0; n], &log_std, &PpoConfig::default())?;
        let out = model.forward(&batch.obs)?;
        let recomputed: Vec<f32> = log_prob(&out.mean, model.log_std(), &batch.actions)?.to_vec1()?;
        let recorded: Vec<f32> = batch.old_log_prob.to_vec1()?;
        let worst = recomputed
            .iter()
            .zip(&recorded)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "largest log-prob mismatch {worst}");
        let exact = recomputed
            .iter()
            .zip(&recorded)
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        assert!(
            exact as f64 / recorded.len() as f64 > 0.99,
            "only {exact} of {} bitwise equal",
            recorded.len()
        );
        Ok(())
    }
}
