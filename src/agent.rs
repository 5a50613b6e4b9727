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
