//! Acting with a policy on a batch of raw observations: normalize with the frozen
//! normalizer, forward, sample (or take the mean). Shared by training and evaluation so both
//! feed the model exactly the same inputs.

use candle_core::{Device, Tensor};
use policy::gaussian::log_prob;
use policy::{ActorCritic, ObsNormalizer, PolicyInput};
use rand::Rng;
use rand_distr::StandardNormal;
use rollout::{TokenStream, history_input, window};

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
    /// The recurrent state after this step, `(h, c)` `[B * hidden]` (LSTM).
    pub state: Option<(Vec<f32>, Vec<f32>)>,
    /// The representation `[B * dim]` and its width: DynaMITE's latent z, the Transformer's
    /// pooled features, or the LSTM's hidden state; `None` for the MLP.
    pub features: Option<(Vec<f32>, usize)>,
}

/// Normalized observations as a feed-forward model input `[B, obs]`.
pub fn obs_input(raw: &[f32], normalizer: &ObsNormalizer) -> anyhow::Result<PolicyInput> {
    let mut x = raw.to_vec();
    normalizer.normalize_slice(&mut x);
    let b = x.len() / normalizer.dim();
    Ok(PolicyInput::Obs(Tensor::from_vec(
        x,
        (b, normalizer.dim()),
        &Device::Cpu,
    )?))
}

/// Values of a batch of inputs.
pub fn values(model: &ActorCritic, input: &PolicyInput) -> anyhow::Result<Vec<f32>> {
    let out = model.forward_sharded(input, None, policy::sharded::INFERENCE_SHARDS)?;
    Ok(out.value.to_vec1()?)
}

/// How actions are chosen.
pub enum Sampling<'a> {
    /// The mean action (evaluation).
    Mean,
    /// Gaussian samples from one stream, row after row.
    Shared(&'a mut rand_chacha::ChaCha8Rng),
    /// Gaussian samples, row `i` from stream `i` (one stream per env column, so a column's
    /// actions do not depend on how columns are split over actors).
    PerRow(&'a mut [rand_chacha::ChaCha8Rng]),
}

/// Acts on a batch of inputs: samples from the Gaussian, or takes the mean.
pub fn act(model: &ActorCritic, input: &PolicyInput, sampling: Sampling<'_>) -> anyhow::Result<Acted> {
    act_clamped(model, input, sampling, None)
}

/// [`act`] with an intervention on the latent (see `policy::LatentClamp`).
pub fn act_clamped(
    model: &ActorCritic,
    input: &PolicyInput,
    sampling: Sampling<'_>,
    clamp: Option<&policy::LatentClamp>,
) -> anyhow::Result<Acted> {
    let out = model.forward_sharded(input, clamp, policy::sharded::INFERENCE_SHARDS)?;
    let mean = out.mean.detach();
    let means: Vec<f32> = mean.flatten_all()?.to_vec1()?;
    let std: Vec<f32> = model.log_std().exp()?.to_vec1()?;
    let act_dim = std.len();
    let actions: Vec<f32> = match sampling {
        Sampling::Shared(rng) => means
            .iter()
            .enumerate()
            .map(|(i, m)| m + std[i % act_dim] * rng.sample::<f32, _>(StandardNormal))
            .collect(),
        Sampling::PerRow(rngs) => {
            assert_eq!(rngs.len() * act_dim, means.len(), "one stream per row");
            means
                .iter()
                .enumerate()
                .map(|(i, m)| m + std[i % act_dim] * rngs[i / act_dim].sample::<f32, _>(StandardNormal))
                .collect()
        }
        Sampling::Mean => means.clone(),
    };
    let a = Tensor::from_vec(actions.clone(), mean.dims(), &Device::Cpu)?;
    let log_probs = log_prob(&mean, &model.log_std().detach(), &a)?.to_vec1()?;
    let state: Option<(Vec<f32>, Vec<f32>)> = match &out.state {
        Some((h, c)) => Some((h.flatten_all()?.to_vec1()?, c.flatten_all()?.to_vec1()?)),
        None => None,
    };
    let features = match (&out.features, &state) {
        (Some(f), _) => Some((f.flatten_all()?.to_vec1()?, f.dim(1)?)),
        (None, Some((h, _))) => Some((h.clone(), h.len() / out.value.dim(0)?.max(1))),
        _ => None,
    };
    Ok(Acted {
        actions,
        log_probs,
        values: out.value.to_vec1()?,
        means,
        state,
        features,
    })
}

/// After a step, each env's action becomes its a_{t-1} unless its episode ended, in which case
/// a_{t-1} is zero and the next token or step is the first of an episode.
pub(crate) fn record_step(prev_act: &mut [f32], first: &mut [bool], actions: &[f32], ended: &[bool]) {
    let ad = sim::ACT_DIM;
    for (env, &done) in ended.iter().enumerate() {
        let dst = &mut prev_act[env * ad..(env + 1) * ad];
        if done {
            dst.iter_mut().for_each(|a| *a = 0.0);
        } else {
            dst.copy_from_slice(&actions[env * ad..(env + 1) * ad]);
        }
        first[env] = done;
    }
}

/// Per-env recurrent state for the LSTM: (h, c), the previous action and the episode-start flag.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RecurrentTracker {
    /// Hidden size.
    pub hidden: usize,
    /// Hidden state per env.
    pub h: Vec<f32>,
    /// Cell state per env.
    pub c: Vec<f32>,
    /// a_{t-1} per env.
    pub prev_act: Vec<f32>,
    /// Whether each env's next step starts an episode (the model zeroes the state there).
    pub first: Vec<bool>,
}

impl RecurrentTracker {
    /// Zero state, every env at an episode start.
    pub fn new(hidden: usize, n_envs: usize) -> Self {
        Self {
            hidden,
            h: vec![0.0; n_envs * hidden],
            c: vec![0.0; n_envs * hidden],
            prev_act: vec![0.0; n_envs * sim::ACT_DIM],
            first: vec![true; n_envs],
        }
    }

    /// A one-step input for `rows = (env, obs, prev_act, first)` from each env's current state.
    pub fn step_input(
        &self,
        rows: &[(usize, &[f32], &[f32], bool)],
        normalizer: &ObsNormalizer,
    ) -> anyhow::Result<PolicyInput> {
        let (od, ad, hd, b) = (sim::OBS_DIM, sim::ACT_DIM, self.hidden, rows.len());
        let mut obs: Vec<f32> = rows.iter().flat_map(|r| r.1.iter().copied()).collect();
        normalizer.normalize_slice(&mut obs);
        let act: Vec<f32> = rows.iter().flat_map(|r| r.2.iter().copied()).collect();
        let first: Vec<f32> = rows.iter().map(|r| f32::from(u8::from(r.3))).collect();
        let h: Vec<f32> = rows
            .iter()
            .flat_map(|r| self.h[r.0 * hd..(r.0 + 1) * hd].iter().copied())
            .collect();
        let c: Vec<f32> = rows
            .iter()
            .flat_map(|r| self.c[r.0 * hd..(r.0 + 1) * hd].iter().copied())
            .collect();
        let dev = Device::Cpu;
        Ok(PolicyInput::Sequence {
            obs: Tensor::from_vec(obs, (b, 1, od), &dev)?,
            prev_act: Tensor::from_vec(act, (b, 1, ad), &dev)?,
            first: Tensor::from_vec(first, (b, 1), &dev)?,
            h0: Tensor::from_vec(h, (b, hd), &dev)?,
            c0: Tensor::from_vec(c, (b, hd), &dev)?,
        })
    }

    /// The input of every env's current step.
    pub fn input(&self, obs: &[f32], normalizer: &ObsNormalizer) -> anyhow::Result<PolicyInput> {
        let (od, ad) = (sim::OBS_DIM, sim::ACT_DIM);
        let rows: Vec<_> = (0..self.first.len())
            .map(|e| {
                (
                    e,
                    &obs[e * od..(e + 1) * od],
                    &self.prev_act[e * ad..(e + 1) * ad],
                    self.first[e],
                )
            })
            .collect();
        self.step_input(&rows, normalizer)
    }

    /// Takes the state the model produced for all envs.
    pub fn set_state(&mut self, state: Option<(Vec<f32>, Vec<f32>)>) {
        if let Some((h, c)) = state {
            self.h = h;
            self.c = c;
        }
    }

    /// Records what happened at a step (as `HistoryTracker::after_step`).
    pub fn after_step(&mut self, actions: &[f32], ended: &[bool]) {
        record_step(&mut self.prev_act, &mut self.first, actions, ended);
    }
}

/// A checkpoint acting with its mean action on a batch of envs (rollouts, renders, eval).
pub struct CheckpointDriver {
    model: ActorCritic,
    normalizer: ObsNormalizer,
    tracker: Option<HistoryTracker>,
    recurrent: Option<RecurrentTracker>,
    streams: Vec<TokenStream>,
    policy_version: u64,
}

impl CheckpointDriver {
    /// Loads `path` (a model file stem, with or without extension), checking that it was
    /// trained on the simulation `sim_identity` names (`task/gains/rewards`).
    pub fn load(path: &std::path::Path, sim_identity: &str, n_envs: usize) -> anyhow::Result<Self> {
        let stem = path.with_extension("");
        let (model, meta) =
            policy::checkpoint::load_model(&stem, &crate::obs_layout(), Some(sim_identity), &Device::Cpu)?;
        Ok(Self::new(model, meta.normalizer, meta.policy_version, n_envs))
    }

    /// A driver for `model` with its frozen `normalizer`.
    pub fn new(model: ActorCritic, normalizer: ObsNormalizer, policy_version: u64, n_envs: usize) -> Self {
        let cfg = model.config().clone();
        let tracker = cfg.uses_history().then(|| HistoryTracker::new(cfg.history_len, n_envs));
        let recurrent = cfg.is_recurrent().then(|| RecurrentTracker::new(cfg.d_model, n_envs));
        Self {
            model,
            normalizer,
            tracker,
            recurrent,
            streams: vec![TokenStream::default(); n_envs],
            policy_version,
        }
    }

    /// Forgets every env's history and state, for a batch of `n_envs` envs at episode starts.
    pub fn reset(&mut self, n_envs: usize) {
        let cfg = self.model.config().clone();
        self.tracker = cfg.uses_history().then(|| HistoryTracker::new(cfg.history_len, n_envs));
        self.recurrent = cfg.is_recurrent().then(|| RecurrentTracker::new(cfg.d_model, n_envs));
        self.streams = vec![TokenStream::default(); n_envs];
    }

    /// The weights version of the loaded checkpoint.
    pub fn policy_version(&self) -> u64 {
        self.policy_version
    }

    /// Mean actions for raw observations of every env.
    pub fn act(&mut self, obs: &[f32]) -> anyhow::Result<Vec<f32>> {
        Ok(self.act_full(obs)?.actions)
    }

    /// Mean actions and everything else the model produced (its representation included).
    pub fn act_full(&mut self, obs: &[f32]) -> anyhow::Result<Acted> {
        self.act_intervened(obs, None).map(|(a, _)| a)
    }

    /// Mean actions with the latent clamped, and the actions the unclamped model would have
    /// taken on the same inputs (`None` without a clamp).
    pub fn act_intervened(
        &mut self,
        obs: &[f32],
        clamp: Option<&policy::LatentClamp>,
    ) -> anyhow::Result<(Acted, Option<Vec<f32>>)> {
        if let Some(r) = &mut self.recurrent {
            let acted = act(&self.model, &r.input(obs, &self.normalizer)?, Sampling::Mean)?;
            r.set_state(acted.state.clone());
            return Ok((acted, None));
        }
        let input = match &self.tracker {
            Some(h) => {
                let input = h.push_and_window(&mut self.streams, obs, &self.normalizer)?;
                // Only the last L-1 tokens are ever read again.
                for s in &mut self.streams {
                    *s = s.tail(h.l - 1, sim::OBS_DIM, sim::ACT_DIM);
                }
                input
            }
            None => obs_input(obs, &self.normalizer)?,
        };
        let acted = act_clamped(&self.model, &input, Sampling::Mean, clamp)?;
        let free = match clamp {
            Some(_) => Some(act(&self.model, &input, Sampling::Mean)?.means),
            None => None,
        };
        Ok((acted, free))
    }

    /// The model's configuration.
    pub fn config(&self) -> &policy::PolicyConfig {
        self.model.config()
    }

    /// Records which envs ended their episode at the last step.
    pub fn after_step(&mut self, actions: &[f32], ended: &[bool]) {
        if let Some(h) = &mut self.tracker {
            h.after_step(actions, ended);
        }
        if let Some(r) = &mut self.recurrent {
            r.after_step(actions, ended);
        }
    }
}

/// Per-env history bookkeeping for the history models: the previous action (zero at an
/// episode start) and whether the next token starts an episode.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct HistoryTracker {
    /// Window length.
    pub l: usize,
    /// a_{t-1} per env.
    pub prev_act: Vec<f32>,
    /// Whether each env's next token is the first of an episode.
    pub first: Vec<bool>,
}

impl HistoryTracker {
    /// All envs at an episode start.
    pub fn new(l: usize, n_envs: usize) -> Self {
        Self {
            l,
            prev_act: vec![0.0; n_envs * sim::ACT_DIM],
            first: vec![true; n_envs],
        }
    }

    /// Appends each env's current token to its stream and returns the windows ending there.
    pub fn push_and_window(
        &self,
        streams: &mut [TokenStream],
        obs: &[f32],
        normalizer: &ObsNormalizer,
    ) -> anyhow::Result<PolicyInput> {
        let (od, ad) = (sim::OBS_DIM, sim::ACT_DIM);
        let (mut wo, mut wa, mut wm) = (Vec::new(), Vec::new(), Vec::new());
        for (env, stream) in streams.iter_mut().enumerate() {
            stream.push(
                &obs[env * od..(env + 1) * od],
                &self.prev_act[env * ad..(env + 1) * ad],
                self.first[env],
            );
            window(stream, stream.len() - 1, self.l, (od, ad), &mut wo, &mut wa, &mut wm);
        }
        Ok(history_input(wo, wa, wm, streams.len(), self.l, (od, ad), normalizer)?)
    }

    /// Windows for tokens that are not (yet) part of the streams: `extra[k] = (env, obs,
    /// prev_act, first)` appended to a copy of that env's recent tokens.
    pub fn peek_windows(
        &self,
        streams: &[TokenStream],
        extra: &[(usize, Vec<f32>, Vec<f32>, bool)],
        normalizer: &ObsNormalizer,
    ) -> anyhow::Result<PolicyInput> {
        let (od, ad) = (sim::OBS_DIM, sim::ACT_DIM);
        let (mut wo, mut wa, mut wm) = (Vec::new(), Vec::new(), Vec::new());
        for (env, obs, prev_act, first) in extra {
            let mut s = streams[*env].tail(self.l - 1, od, ad);
            s.push(obs, prev_act, *first);
            window(&s, s.len() - 1, self.l, (od, ad), &mut wo, &mut wa, &mut wm);
        }
        Ok(history_input(wo, wa, wm, extra.len(), self.l, (od, ad), normalizer)?)
    }

    /// Records what happened at a step: the action becomes a_{t-1} unless the episode ended.
    pub fn after_step(&mut self, actions: &[f32], ended: &[bool]) {
        record_step(&mut self.prev_act, &mut self.first, actions, ended);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::PolicyConfig;
    use rand::SeedableRng;
    use rollout::RolloutStorage;

    /// The stored actions as the update's `[S, act]` tensor.
    fn stored_actions(storage: &RolloutStorage) -> candle_core::Result<Tensor> {
        let rows = storage.t * storage.n;
        Tensor::from_vec(storage.actions.clone(), (rows, storage.act_dim()), &Device::Cpu)
    }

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
            let acted = act(&model, &obs_input(&obs, &normalizer)?, Sampling::Shared(&mut rng))?;
            storage.push_step(&obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
            for i in 0..n {
                storage.set_outcome(i, 0.0, i % 7 == 0, false, 0.0);
            }
        }
        let out = model.forward_input(&storage.inputs(&normalizer)?)?;
        let actions = stored_actions(&storage)?;
        let recomputed: Vec<f32> = log_prob(&out.mean, model.log_std(), &actions)?.to_vec1()?;
        let recorded = storage.log_probs.clone();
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

    /// The same invariant for a history model, with episode boundaries inside the chunk and a
    /// prefix carried over from the previous chunk.
    #[test]
    fn history_model_log_probs_are_aligned_across_episode_boundaries_and_chunks() -> anyhow::Result<()> {
        use rollout::HistoryStore;
        let cfg = PolicyConfig {
            kind: policy::ModelKind::Dynamite,
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 4, &Device::Cpu)?;
        let normalizer = ObsNormalizer::new(48);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (t, n) = (6, 16);
        let mut tracker = HistoryTracker::new(cfg.history_len, n);
        let mut prefixes = vec![TokenStream::default(); n];
        for chunk in 0..2 {
            let mut storage = RolloutStorage::new(t, n, 48, 12);
            storage.history = Some(HistoryStore::new(cfg.history_len, std::mem::take(&mut prefixes)));
            for step in 0..t {
                let obs: Vec<f32> = (0..n * 48).map(|_| rng.random_range(-3.0..3.0)).collect();
                let store = storage.history.as_mut().expect("history store");
                let input = tracker.push_and_window(&mut store.streams, &obs, &normalizer)?;
                let acted = act(&model, &input, Sampling::Shared(&mut rng))?;
                storage.push_step(&obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
                let ended: Vec<bool> = (0..n).map(|e| (e + step + chunk) % 4 == 0).collect();
                for (e, &d) in ended.iter().enumerate() {
                    storage.set_outcome(e, 0.0, d, false, 0.0);
                }
                tracker.after_step(&acted.actions, &ended);
            }
            let out = model.forward_input(&storage.inputs(&normalizer)?)?;
            let actions = stored_actions(&storage)?;
            let recomputed: Vec<f32> = log_prob(&out.mean, model.log_std(), &actions)?.to_vec1()?;
            let recorded = storage.log_probs.clone();
            let worst = recomputed
                .iter()
                .zip(&recorded)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1e-4, "chunk {chunk}: largest log-prob mismatch {worst}");
            let store = storage.history.as_ref().expect("history store");
            prefixes = store
                .streams
                .iter()
                .map(|s| s.tail(cfg.history_len - 1, 48, 12))
                .collect();
        }
        Ok(())
    }

    /// The LSTM: the update re-runs the recurrence over the chunk from the stored initial state,
    /// zeroing it at episode starts, and recovers exactly the act-time log-probs (and, unlike the
    /// studied code, feeds a_{t-1}, never the action being scored).
    #[test]
    fn lstm_log_probs_are_aligned_with_truncated_bptt_from_the_stored_state() -> anyhow::Result<()> {
        use rollout::RecurrentStore;
        let cfg = PolicyConfig {
            kind: policy::ModelKind::Lstm,
            ..Default::default()
        };
        let model = ActorCritic::new(&cfg, 4, &Device::Cpu)?;
        let normalizer = ObsNormalizer::new(48);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (t, n) = (6, 8);
        let mut tracker = RecurrentTracker::new(cfg.d_model, n);
        for chunk in 0..2 {
            let mut storage = RolloutStorage::new(t, n, 48, 12);
            let mut store = RecurrentStore {
                hidden: cfg.d_model,
                h0: tracker.h.clone(),
                c0: tracker.c.clone(),
                prev_act: vec![],
                first: vec![],
            };
            for step in 0..t {
                let obs: Vec<f32> = (0..n * 48).map(|_| rng.random_range(-3.0..3.0)).collect();
                store.prev_act.extend_from_slice(&tracker.prev_act);
                store.first.extend_from_slice(&tracker.first);
                let mut acted = act(&model, &tracker.input(&obs, &normalizer)?, Sampling::Shared(&mut rng))?;
                tracker.set_state(acted.state.take());
                storage.push_step(&obs, &acted.actions, &acted.log_probs, &acted.values, &acted.means);
                let ended: Vec<bool> = (0..n).map(|e| (e + step + chunk) % 3 == 0).collect();
                for (e, &d) in ended.iter().enumerate() {
                    storage.set_outcome(e, 0.0, d, false, 0.0);
                }
                tracker.after_step(&acted.actions, &ended);
            }
            storage.recurrent = Some(store);
            let out = model.forward_input(&storage.inputs(&normalizer)?)?;
            let actions = stored_actions(&storage)?;
            let recomputed: Vec<f32> = log_prob(&out.mean, model.log_std(), &actions)?.to_vec1()?;
            let recorded = storage.log_probs.clone();
            let worst = recomputed
                .iter()
                .zip(&recorded)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst <= 1e-4, "chunk {chunk}: largest log-prob mismatch {worst}");
        }
        Ok(())
    }
}
