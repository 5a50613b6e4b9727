//! Rollout storage: `T` steps of `N` envs, time-major (`index = t * N + env`), and the model
//! inputs rebuilt from it as they were at act time (the learner turns it into a PPO batch).

use candle_core::{Device, Result, Tensor};
use policy::{ObsNormalizer, PolicyInput};

use crate::history::{TokenStream, window};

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
    /// History models: window length and each env's token stream (prefix, then the chunk).
    pub history: Option<HistoryStore>,
    /// Normalized factor targets per sample (`t * n + env` rows) and their mask.
    pub targets: Option<(Vec<f32>, Vec<f32>)>,
    /// Recurrent models: the state at the chunk start and the per-step inputs besides `obs`.
    pub recurrent: Option<RecurrentStore>,
    len: usize,
}

/// What a recurrent update needs to re-run the LSTM over the chunk (truncated BPTT from the
/// stored initial state).
#[derive(Debug, Clone)]
pub struct RecurrentStore {
    /// Hidden size.
    pub hidden: usize,
    /// Hidden state at the chunk start, `n * hidden`.
    pub h0: Vec<f32>,
    /// Cell state at the chunk start, `n * hidden`.
    pub c0: Vec<f32>,
    /// a_{t-1} per step and env (time-major), `t * n * act`.
    pub prev_act: Vec<f32>,
    /// Episode-start flag per step and env (time-major).
    pub first: Vec<bool>,
}

/// The token streams of a history model's rollout.
#[derive(Debug, Clone)]
pub struct HistoryStore {
    /// Window length L.
    pub l: usize,
    /// Per env: the L-1 tokens before the chunk, then one token per step.
    pub streams: Vec<TokenStream>,
    /// Per env: how many prefix tokens its stream starts with.
    pub prefix_len: Vec<usize>,
}

impl HistoryStore {
    /// Streams that start with `prefixes` (the tails of the previous chunk).
    pub fn new(l: usize, prefixes: Vec<TokenStream>) -> Self {
        let prefix_len = prefixes.iter().map(TokenStream::len).collect();
        Self {
            l,
            streams: prefixes,
            prefix_len,
        }
    }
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
            history: None,
            targets: None,
            recurrent: None,
            len: 0,
        }
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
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

    /// Model inputs for every sample, time-major: normalized observations, or the history
    /// window of each (step, env) rebuilt from the env's stream exactly as at act time.
    pub fn inputs(&self, normalizer: &ObsNormalizer) -> Result<PolicyInput> {
        let (s, dev) = (self.t * self.n, Device::Cpu);
        if let Some(r) = &self.recurrent {
            return self.sequence_input(r, normalizer);
        }
        let Some(h) = &self.history else {
            let mut obs = self.obs.clone();
            normalizer.normalize_slice(&mut obs);
            return Ok(PolicyInput::Obs(Tensor::from_vec(obs, (s, self.obs_dim), &dev)?));
        };
        let (mut obs, mut act, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..self.t {
            for env in 0..self.n {
                window(
                    &h.streams[env],
                    h.prefix_len[env] + t,
                    h.l,
                    (self.obs_dim, self.act_dim),
                    &mut obs,
                    &mut act,
                    &mut mask,
                );
            }
        }
        history_input(obs, act, mask, s, h.l, (self.obs_dim, self.act_dim), normalizer)
    }
}

impl RolloutStorage {
    /// The chunk as `n` sequences of `t` steps (env-major inputs; outputs come out time-major,
    /// matching the storage order).
    fn sequence_input(&self, r: &RecurrentStore, normalizer: &ObsNormalizer) -> Result<PolicyInput> {
        let (t_len, n, od, ad) = (self.t, self.n, self.obs_dim, self.act_dim);
        let mut obs_tm = self.obs.clone();
        normalizer.normalize_slice(&mut obs_tm);
        let (mut obs, mut act, mut first) = (Vec::new(), Vec::new(), Vec::new());
        for env in 0..n {
            for t in 0..t_len {
                let i = t * n + env;
                obs.extend_from_slice(&obs_tm[i * od..(i + 1) * od]);
                act.extend_from_slice(&r.prev_act[i * ad..(i + 1) * ad]);
                first.push(f32::from(u8::from(r.first[i])));
            }
        }
        let dev = Device::Cpu;
        Ok(PolicyInput::Sequence {
            obs: Tensor::from_vec(obs, (n, t_len, od), &dev)?,
            prev_act: Tensor::from_vec(act, (n, t_len, ad), &dev)?,
            first: Tensor::from_vec(first, (n, t_len), &dev)?,
            h0: Tensor::from_vec(r.h0.clone(), (n, r.hidden), &dev)?,
            c0: Tensor::from_vec(r.c0.clone(), (n, r.hidden), &dev)?,
        })
    }
}

/// Tensors of `rows` raw windows; observations are normalized (padding stays zero).
pub fn history_input(
    mut obs: Vec<f32>,
    act: Vec<f32>,
    mask: Vec<f32>,
    rows: usize,
    l: usize,
    dims: (usize, usize),
    normalizer: &ObsNormalizer,
) -> Result<PolicyInput> {
    let (obs_dim, act_dim) = dims;
    normalizer.normalize_slice(&mut obs);
    for (token, m) in obs.chunks_exact_mut(obs_dim).zip(&mask) {
        if *m == 0.0 {
            token.iter_mut().for_each(|x| *x = 0.0);
        }
    }
    let dev = Device::Cpu;
    Ok(PolicyInput::History {
        obs: Tensor::from_vec(obs, (rows, l, obs_dim), &dev)?,
        prev_act: Tensor::from_vec(act, (rows, l, act_dim), &dev)?,
        mask: Tensor::from_vec(mask, (rows, l), &dev)?,
    })
}
