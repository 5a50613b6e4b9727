//! Rollout storage for feed-forward policies: `T` steps of `N` envs, time-major
//! (`index = t * N + env`), turned into a PPO batch with GAE.

use candle_core::{Device, Result, Tensor};
use policy::ObsNormalizer;

use crate::gae::gae;
use crate::ppo::{PpoBatch, PpoConfig};

/// One iteration's samples.
#[derive(Debug, Clone)]
pub struct RolloutStorage {
    /// Steps per env.
    pub t: usize,
    /// Envs.
    pub n: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Raw observations.
    pub obs: Vec<f32>,
    /// Actions taken.
    pub actions: Vec<f32>,
    /// Behaviour log-probs.
    pub log_probs: Vec<f32>,
    /// Behaviour values.
    pub values: Vec<f32>,
    /// Behaviour action means.
    pub means: Vec<f32>,
    /// Rewards.
    pub rewards: Vec<f32>,
    /// Terminations.
    pub terminated: Vec<bool>,
    /// Episode ends (terminations and time-outs).
    pub episode_end: Vec<bool>,
    /// Value of the final observation of time-outs (0 elsewhere; filled by the collector).
    pub timeout_values: Vec<f32>,
    len: usize,
}

impl RolloutStorage {
    /// Empty storage for `t` steps of `n` envs.
    pub fn new(t: usize, n: usize, obs_dim: usize, act_dim: usize) -> Self {
        let s = t * n;
        Self {
            t,
            n,
            obs_dim,
            act_dim,
            obs: Vec::with_capacity(s * obs_dim),
            actions: Vec::with_capacity(s * act_dim),
            log_probs: Vec::with_capacity(s),
            values: Vec::with_capacity(s),
            means: Vec::with_capacity(s * act_dim),
            rewards: vec![0.0; s],
            terminated: vec![false; s],
            episode_end: vec![false; s],
            timeout_values: vec![0.0; s],
            len: 0,
        }
    }

    /// Steps stored so far.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends what the policy did at one step (all envs); the outcome is set by `set_outcome`.
    pub fn push_step(&mut self, obs: &[f32], actions: &[f32], log_probs: &[f32], values: &[f32], means: &[f32]) {
        assert!(self.len < self.t, "rollout storage is full");
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(actions);
        self.log_probs.extend_from_slice(log_probs);
        self.values.extend_from_slice(values);
        self.means.extend_from_slice(means);
        self.len += 1;
    }

    /// Records the outcome of env `env` at the last pushed step.
    pub fn set_outcome(&mut self, env: usize, reward: f32, terminated: bool, truncated: bool, timeout_value: f32) {
        let i = (self.len - 1) * self.n + env;
        self.rewards[i] = reward;
        self.terminated[i] = terminated;
        self.episode_end[i] = terminated || truncated;
        self.timeout_values[i] = if truncated && !terminated { timeout_value } else { 0.0 };
    }

    /// GAE per env column (bootstrapping the last step from `last_values`), advantages
    /// normalized over the batch, and tensors for the update.
    pub fn to_batch(
        &self,
        normalizer: &ObsNormalizer,
        last_values: &[f32],
        log_std: &[f32],
        cfg: &PpoConfig,
    ) -> Result<PpoBatch> {
        let (t_len, n) = (self.t, self.n);
        let s = t_len * n;
        let mut adv = vec![0.0f32; s];
        let mut ret = vec![0.0f32; s];
        for env in 0..n {
            let col = |v: &[f32]| (0..t_len).map(|t| v[t * n + env]).collect::<Vec<f32>>();
            let colb = |v: &[bool]| (0..t_len).map(|t| v[t * n + env]).collect::<Vec<bool>>();
            let values = col(&self.values);
            let end = colb(&self.episode_end);
            let next_values: Vec<f32> = (0..t_len)
                .map(|t| {
                    if end[t] {
                        self.timeout_values[t * n + env]
                    } else if t + 1 < t_len {
                        values[t + 1]
                    } else {
                        last_values[env]
                    }
                })
                .collect();
            let (a, r) = gae(
                &col(&self.rewards),
                &values,
                &next_values,
                &colb(&self.terminated),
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
        let mut obs = self.obs.clone();
        normalizer.normalize_slice(&mut obs);
        let dev = Device::Cpu;
        Ok(PpoBatch {
            obs: Tensor::from_vec(obs, (s, self.obs_dim), &dev)?,
            actions: Tensor::from_vec(self.actions.clone(), (s, self.act_dim), &dev)?,
            old_log_prob: Tensor::from_vec(self.log_probs.clone(), s, &dev)?,
            old_values: Tensor::from_vec(self.values.clone(), s, &dev)?,
            old_mean: Tensor::from_vec(self.means.clone(), (s, self.act_dim), &dev)?,
            old_log_std: Tensor::from_vec(log_std.to_vec(), self.act_dim, &dev)?,
            advantages: Tensor::from_vec(adv, s, &dev)?,
            returns: Tensor::from_vec(ret, s, &dev)?,
        })
    }
}
