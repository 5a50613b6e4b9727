//! Rollout collection: `rollout_len` control steps of a `VecEnv` under one frozen policy version,
//! stored exactly as the PPO update needs them (raw observations, actions, behaviour log-probs,
//! values and means, rewards, flags, factor targets, the history prefix or the LSTM's
//! chunk-start state, the values of time-outs' true final observations, and the bootstrap value
//! after the last step). `dynamite train` feeds a rollout straight to the update; an actor turns
//! it into a `TrajectoryChunk` (see [`crate::chunk`]).

use std::time::Instant;

use anyhow::Context;

use policy::{ActorCritic, ModelKind, ObsNormalizer, PolicyConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rollout::{HistoryStore, RecurrentStore, RolloutStorage, TokenStream};
use sim::{EpisodeSummary, SimConfig, VecEnv};

use crate::agent::{HistoryTracker, RecurrentTracker, Sampling, act, obs_input, values};

/// One time-out inside a rollout.
#[derive(Debug, Clone)]
pub struct TimeoutRecord {
    /// Step index in the rollout.
    pub step: usize,
    /// Env column.
    pub env: usize,
    /// The true final observation.
    pub final_obs: Vec<f32>,
    /// Its value under the rollout's policy (with its history window or recurrent state).
    pub value: f32,
    /// Recurrent models: the (h, c) state after the episode's last step.
    pub state: Option<(Vec<f32>, Vec<f32>)>,
}

/// What one `collect` produced.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// The samples, ready for `to_batch`.
    pub storage: RolloutStorage,
    /// Value of the observation after the last step, per env.
    pub last_values: Vec<f32>,
    /// The observation after the last step, `n * obs`.
    pub next_obs: Vec<f32>,
    /// a_{t-1} of every step (zero at an episode start), time-major `t * n * act`.
    pub prev_actions: Vec<f32>,
    /// Whether each step starts an episode, time-major `t * n`.
    pub episode_start: Vec<bool>,
    /// Time-outs inside the rollout.
    pub timeouts: Vec<TimeoutRecord>,
    /// Episodes that ended, with their env column.
    pub episodes: Vec<(usize, EpisodeSummary)>,
    /// Seconds spent stepping the simulation.
    pub sim_seconds: f64,
    /// Seconds spent in policy inference.
    pub inference_seconds: f64,
}

/// A batch of envs and the acting state that persists across rollouts.
pub struct Collector {
    venv: VecEnv,
    obs: Vec<f32>,
    rollout_len: usize,
    want_targets: bool,
    tracker: Option<HistoryTracker>,
    prefixes: Vec<TokenStream>,
    recurrent: Option<RecurrentTracker>,
    prev_act: Vec<f32>,
    first: Vec<bool>,
    rngs: Vec<ChaCha8Rng>,
}

/// What `Collector::state_bytes` saves.
#[derive(serde::Serialize, serde::Deserialize)]
struct CollectorState {
    envs: Vec<u8>,
    obs: Vec<f32>,
    tracker: Option<HistoryTracker>,
    prefixes: Vec<TokenStream>,
    recurrent: Option<RecurrentTracker>,
    prev_act: Vec<f32>,
    first: Vec<bool>,
    rngs: Vec<ChaCha8Rng>,
}

/// The action-sampling stream of global env column `env` of run `seed`.
pub fn action_rng(seed: u64, env: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_EED0_FAC7);
    rng.set_stream(env as u64);
    rng
}

impl Collector {
    /// `n_envs` envs (global columns `env_offset..`) of run `seed` for `model` configurations,
    /// stepping on `sim_threads` threads.
    pub fn new(
        sim: SimConfig,
        model: &PolicyConfig,
        n_envs: usize,
        rollout_len: usize,
        seed: u64,
        env_offset: usize,
        sim_threads: usize,
    ) -> anyhow::Result<Self> {
        let venv = VecEnv::new(sim, n_envs, seed, env_offset as u64, sim_threads)?;
        let obs = venv.observations();
        Ok(Self {
            venv,
            obs,
            rollout_len,
            want_targets: model.kind == ModelKind::Dynamite,
            tracker: model
                .uses_history()
                .then(|| HistoryTracker::new(model.history_len, n_envs)),
            prefixes: vec![TokenStream::default(); n_envs],
            recurrent: model
                .is_recurrent()
                .then(|| RecurrentTracker::new(model.d_model, n_envs)),
            prev_act: vec![0.0; n_envs * sim::ACT_DIM],
            first: vec![true; n_envs],
            rngs: (env_offset..env_offset + n_envs).map(|e| action_rng(seed, e)).collect(),
        })
    }

    /// Env columns.
    pub fn n_envs(&self) -> usize {
        self.first.len()
    }

    /// Sets the randomization curriculum's scale in every env (from each env's next episode on).
    pub fn set_randomization_scale(&mut self, scale: f32) {
        self.venv.set_randomization_scale(scale);
    }

    /// Switches the envs' pushes to the task's late regime (`task.pushes.late`) or back.
    pub fn set_late_pushes(&mut self, late: bool) {
        self.venv.set_late_pushes(late);
    }

    /// Envs whose physics diverged so far.
    pub fn n_diverged(&self) -> u64 {
        self.venv.n_diverged()
    }

    /// The action-sampling streams, one per env column (saved with training state).
    pub fn rngs(&self) -> &[ChaCha8Rng] {
        &self.rngs
    }

    /// Replaces the action-sampling streams (resume); their number must match the envs.
    pub fn set_rngs(&mut self, rngs: Vec<ChaCha8Rng>) -> anyhow::Result<()> {
        if rngs.len() != self.rngs.len() {
            anyhow::bail!("{} action streams for {} envs", rngs.len(), self.rngs.len());
        }
        self.rngs = rngs;
        Ok(())
    }

    /// Everything the next rollout depends on (the envs' full state, the pending observations,
    /// history prefixes, recurrent states and action streams) as bytes: restoring them gives
    /// bitwise the rollouts the saved collector would have produced.
    pub fn state_bytes(&self) -> anyhow::Result<Vec<u8>> {
        let state = CollectorState {
            envs: self.venv.state_bytes()?,
            obs: self.obs.clone(),
            tracker: self.tracker.clone(),
            prefixes: self.prefixes.clone(),
            recurrent: self.recurrent.clone(),
            prev_act: self.prev_act.clone(),
            first: self.first.clone(),
            rngs: self.rngs.clone(),
        };
        Ok(postcard::to_stdvec(&state)?)
    }

    /// Restores a state written by `state_bytes` by a collector of the same layout.
    pub fn restore_state(&mut self, bytes: &[u8]) -> anyhow::Result<()> {
        let state: CollectorState = postcard::from_bytes(bytes).context("decoding the collector state")?;
        let n = self.n_envs();
        if state.first.len() != n
            || state.rngs.len() != n
            || state.obs.len() != self.obs.len()
            || state.tracker.is_some() != self.tracker.is_some()
            || state.recurrent.is_some() != self.recurrent.is_some()
            || state.prefixes.len() != self.prefixes.len()
        {
            anyhow::bail!("the saved collector state is for another env layout or model");
        }
        self.venv.restore_state(&state.envs)?;
        self.obs = state.obs;
        self.tracker = state.tracker;
        self.prefixes = state.prefixes;
        self.recurrent = state.recurrent;
        self.prev_act = state.prev_act;
        self.first = state.first;
        self.rngs = state.rngs;
        Ok(())
    }

    /// Runs one rollout with `model` and the normalizer `frozen` for this weights version.
    pub fn collect(&mut self, model: &ActorCritic, frozen: &ObsNormalizer) -> anyhow::Result<Rollout> {
        let (n, horizon, od, ad) = (self.n_envs(), self.rollout_len, sim::OBS_DIM, sim::ACT_DIM);
        let (mut t_sim, mut t_inf) = (0.0f64, 0.0f64);
        let mut storage = RolloutStorage::new(horizon, n, od, ad);
        if let Some(h) = &self.tracker {
            storage.history = Some(HistoryStore::new(h.l, std::mem::take(&mut self.prefixes)));
        }
        if let Some(r) = &self.recurrent {
            storage.recurrent = Some(RecurrentStore {
                hidden: r.hidden,
                h0: r.h.clone(),
                c0: r.c.clone(),
                prev_act: Vec::new(),
                first: Vec::new(),
            });
        }
        let (mut targets, mut target_mask) = (Vec::new(), Vec::new());
        let (mut prev_actions, mut episode_start) = (Vec::new(), Vec::new());
        let (mut timeouts, mut episodes) = (Vec::new(), Vec::new());
        for step_index in 0..horizon {
            let t0 = Instant::now();
            prev_actions.extend_from_slice(&self.prev_act);
            episode_start.extend_from_slice(&self.first);
            let input = match (
                &self.tracker,
                &mut storage.history,
                &self.recurrent,
                &mut storage.recurrent,
            ) {
                (Some(h), Some(store), _, _) => h.push_and_window(&mut store.streams, &self.obs, frozen)?,
                (_, _, Some(r), Some(store)) => {
                    store.prev_act.extend_from_slice(&r.prev_act);
                    store.first.extend_from_slice(&r.first);
                    r.input(&self.obs, frozen)?
                }
                _ => obs_input(&self.obs, frozen)?,
            };
            let mut acted = act(model, &input, Sampling::PerRow(&mut self.rngs))?;
            if let Some(r) = &mut self.recurrent {
                r.set_state(acted.state.take());
            }
            t_inf += t0.elapsed().as_secs_f64();
            if self.want_targets {
                let (t, m) = self.venv.normalized_factor_targets();
                targets.extend(t);
                target_mask = m.iter().map(|&b| f32::from(u8::from(b))).collect();
            }
            let t0 = Instant::now();
            let step = self.venv.step(&acted.actions);
            t_sim += t0.elapsed().as_secs_f64();
            storage.push_step(&self.obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
            let t0 = Instant::now();
            let ended_by_timeout: Vec<(usize, Vec<f32>)> = step
                .final_obs
                .iter()
                .filter(|(i, _)| step.truncated[*i] && !step.terminated[*i])
                .map(|(i, o)| (*i, o.to_vec()))
                .collect();
            let final_values = self.timeout_values(model, frozen, &storage, &ended_by_timeout, &acted.actions)?;
            t_inf += t0.elapsed().as_secs_f64();
            for i in 0..n {
                let tv = ended_by_timeout
                    .iter()
                    .position(|(j, _)| *j == i)
                    .map(|k| final_values[k])
                    .unwrap_or(0.0);
                storage.set_outcome(i, step.rewards[i], step.terminated[i], step.truncated[i], tv);
            }
            for ((env, final_obs), value) in ended_by_timeout.into_iter().zip(final_values) {
                let hd = self.recurrent.as_ref().map(|r| r.hidden).unwrap_or(0);
                let state = self.recurrent.as_ref().map(|r| {
                    (
                        r.h[env * hd..(env + 1) * hd].to_vec(),
                        r.c[env * hd..(env + 1) * hd].to_vec(),
                    )
                });
                timeouts.push(TimeoutRecord {
                    step: step_index,
                    env,
                    final_obs,
                    value,
                    state,
                });
            }
            let ended: Vec<bool> = (0..n).map(|i| step.terminated[i] || step.truncated[i]).collect();
            if let Some(h) = &mut self.tracker {
                h.after_step(&acted.actions, &ended);
            }
            if let Some(r) = &mut self.recurrent {
                r.after_step(&acted.actions, &ended);
            }
            crate::agent::record_step(&mut self.prev_act, &mut self.first, &acted.actions, &ended);
            episodes.extend(step.episodes);
            self.obs = step.obs;
        }
        if self.want_targets {
            storage.targets = Some((targets, target_mask));
        }
        let t0 = Instant::now();
        let last_values = self.bootstrap_values(model, frozen, &storage)?;
        t_inf += t0.elapsed().as_secs_f64();
        if let (Some(h), Some(store)) = (&self.tracker, &storage.history) {
            self.prefixes = store.streams.iter().map(|s| s.tail(h.l - 1, od, ad)).collect();
        }
        Ok(Rollout {
            storage,
            last_values,
            next_obs: self.obs.clone(),
            prev_actions,
            episode_start,
            timeouts,
            episodes,
            sim_seconds: t_sim,
            inference_seconds: t_inf,
        })
    }

    /// Values of the final observations of time-outs (with their histories or states).
    fn timeout_values(
        &self,
        model: &ActorCritic,
        normalizer: &ObsNormalizer,
        storage: &RolloutStorage,
        timeouts: &[(usize, Vec<f32>)],
        actions: &[f32],
    ) -> anyhow::Result<Vec<f32>> {
        if timeouts.is_empty() {
            return Ok(Vec::new());
        }
        let ad = sim::ACT_DIM;
        if let Some(r) = &self.recurrent {
            // One more step from the state after this step, with the final observation and the
            // episode's last action.
            let rows: Vec<_> = timeouts
                .iter()
                .map(|(e, o)| (*e, o.as_slice(), &actions[e * ad..(e + 1) * ad], false))
                .collect();
            return values(model, &r.step_input(&rows, normalizer)?);
        }
        match (&self.tracker, &storage.history) {
            (Some(h), Some(store)) => {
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

    /// Values of the observation after the rollout's last step.
    fn bootstrap_values(
        &self,
        model: &ActorCritic,
        frozen: &ObsNormalizer,
        storage: &RolloutStorage,
    ) -> anyhow::Result<Vec<f32>> {
        let (od, ad) = (sim::OBS_DIM, sim::ACT_DIM);
        if let Some(r) = &self.recurrent {
            return values(model, &r.input(&self.obs, frozen)?);
        }
        match (&self.tracker, &storage.history) {
            (Some(h), Some(store)) => {
                let next: Vec<_> = (0..self.n_envs())
                    .map(|e| {
                        (
                            e,
                            self.obs[e * od..(e + 1) * od].to_vec(),
                            h.prev_act[e * ad..(e + 1) * ad].to_vec(),
                            h.first[e],
                        )
                    })
                    .collect();
                values(model, &h.peek_windows(&store.streams, &next, frozen)?)
            }
            _ => values(model, &obs_input(&self.obs, frozen)?),
        }
    }
}
