//! Trajectory chunks from the bus into one iteration's [`RolloutStorage`].
//!
//! Chunks arrive validated (`proto::validate::check_chunk`); here their env columns are laid
//! side by side in `env_offset` order, so a batch assembled from actors is the same batch a
//! single process would have stored for the same env columns.

use proto::TrajectoryChunk;

use rollout::TokenStream;
use rollout::{HistoryStore, RecurrentStore, RolloutStorage};

/// A batch assembled from chunks.
#[derive(Debug, Clone)]
pub struct Assembled {
    /// The samples.
    pub storage: RolloutStorage,
    /// Bootstrap values after the last step, per env column.
    pub last_values: Vec<f32>,
}

fn f32s(t: &Option<proto::Tensor>) -> Vec<f32> {
    t.as_ref().and_then(proto::Tensor::to_f32).unwrap_or_default()
}

fn bools(b: &[u8]) -> Vec<bool> {
    proto::unflags(b).unwrap_or_default()
}

/// Lays `chunks` (validated, equal `steps`) side by side in `env_offset` order.
/// `history_len` is the policy's window (history models) or 0.
pub fn assemble(chunks: &[&TrajectoryChunk], history_len: usize, obs_dim: usize, act_dim: usize) -> Assembled {
    let mut chunks: Vec<&TrajectoryChunk> = chunks.to_vec();
    chunks.sort_by_key(|c| c.env_offset);
    let t = chunks.first().map(|c| c.steps as usize).unwrap_or(0);
    let n: usize = chunks.iter().map(|c| c.n_envs as usize).sum();
    let mut s = RolloutStorage::new(t, n, obs_dim, act_dim);
    let cols: Vec<ChunkColumns> = chunks.iter().map(|c| ChunkColumns::new(c)).collect();
    for step in 0..t {
        let (mut obs, mut act, mut lp, mut val, mut mean) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for c in &cols {
            let r = step * c.n..(step + 1) * c.n;
            obs.extend_from_slice(&c.obs[r.start * obs_dim..r.end * obs_dim]);
            act.extend_from_slice(&c.actions[r.start * act_dim..r.end * act_dim]);
            lp.extend_from_slice(&c.log_probs[r.clone()]);
            val.extend_from_slice(&c.values[r.clone()]);
            mean.extend_from_slice(&c.means[r.start * act_dim..r.end * act_dim]);
        }
        s.push_step(&obs, &act, &lp, &val, &mean);
        let mut col = 0;
        for c in &cols {
            for env in 0..c.n {
                let i = step * c.n + env;
                s.set_outcome(col, c.rewards[i], c.terminated[i], c.truncated[i], c.timeout_values[i]);
                col += 1;
            }
        }
    }
    let any_targets = cols.iter().all(|c| !c.targets.is_empty()) && !cols.is_empty();
    if any_targets {
        let k = cols[0].target_mask.len();
        let mut targets = Vec::with_capacity(t * n * k);
        for step in 0..t {
            for c in &cols {
                targets.extend_from_slice(&c.targets[step * c.n * k..(step + 1) * c.n * k]);
            }
        }
        s.targets = Some((targets, cols[0].target_mask.clone()));
    }
    if history_len > 0 {
        let (mut streams, mut prefix_len) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let p = history_len - 1;
        for c in &cols {
            for env in 0..c.n {
                let len = c.prefix_len[env];
                let mut stream = TokenStream::default();
                for slot in env * p + (p - len)..(env + 1) * p {
                    stream.push(
                        &c.prefix_obs[slot * obs_dim..(slot + 1) * obs_dim],
                        &c.prefix_prev_act[slot * act_dim..(slot + 1) * act_dim],
                        c.prefix_first[slot],
                    );
                }
                for step in 0..t {
                    let i = step * c.n + env;
                    stream.push(
                        &c.obs[i * obs_dim..(i + 1) * obs_dim],
                        &c.prev_actions[i * act_dim..(i + 1) * act_dim],
                        c.episode_start[i],
                    );
                }
                streams.push(stream);
                prefix_len.push(len);
            }
        }
        s.history = Some(HistoryStore {
            l: history_len,
            streams,
            prefix_len,
        });
    }
    if cols.iter().all(|c| !c.h0.is_empty()) && !cols.is_empty() {
        let hidden = cols[0].h0.len() / cols[0].n;
        let (mut h0, mut c0, mut prev_act, mut first) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for c in &cols {
            h0.extend_from_slice(&c.h0);
            c0.extend_from_slice(&c.c0);
        }
        for step in 0..t {
            for c in &cols {
                prev_act.extend_from_slice(&c.prev_actions[step * c.n * act_dim..(step + 1) * c.n * act_dim]);
                first.extend_from_slice(&c.episode_start[step * c.n..(step + 1) * c.n]);
            }
        }
        s.recurrent = Some(RecurrentStore {
            hidden,
            h0,
            c0,
            prev_act,
            first,
        });
    }
    let last_values = cols.iter().flat_map(|c| c.bootstrap.iter().copied()).collect();
    Assembled {
        storage: s,
        last_values,
    }
}

/// One chunk's arrays, unpacked.
struct ChunkColumns {
    n: usize,
    obs: Vec<f32>,
    actions: Vec<f32>,
    log_probs: Vec<f32>,
    values: Vec<f32>,
    means: Vec<f32>,
    rewards: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    episode_start: Vec<bool>,
    prev_actions: Vec<f32>,
    timeout_values: Vec<f32>,
    targets: Vec<f32>,
    target_mask: Vec<f32>,
    prefix_obs: Vec<f32>,
    prefix_prev_act: Vec<f32>,
    prefix_first: Vec<bool>,
    prefix_len: Vec<usize>,
    h0: Vec<f32>,
    c0: Vec<f32>,
    bootstrap: Vec<f32>,
}

impl ChunkColumns {
    fn new(c: &TrajectoryChunk) -> Self {
        let n = c.n_envs as usize;
        let mut timeout_values = vec![0.0; c.steps as usize * n];
        for to in &c.timeouts {
            timeout_values[to.step as usize * n + to.env as usize] = to.value;
        }
        Self {
            n,
            obs: f32s(&c.obs),
            actions: f32s(&c.actions),
            log_probs: f32s(&c.log_probs),
            values: f32s(&c.values),
            means: f32s(&c.means),
            rewards: f32s(&c.rewards),
            terminated: bools(&c.terminated),
            truncated: bools(&c.truncated),
            episode_start: bools(&c.episode_start),
            prev_actions: f32s(&c.prev_actions),
            timeout_values,
            targets: f32s(&c.targets),
            target_mask: f32s(&c.target_mask),
            prefix_obs: f32s(&c.prefix_obs),
            prefix_prev_act: f32s(&c.prefix_prev_act),
            prefix_first: bools(&c.prefix_first),
            prefix_len: c.prefix_len.iter().map(|&l| l as usize).collect(),
            h0: f32s(&c.h0),
            c0: f32s(&c.c0),
            bootstrap: f32s(&c.bootstrap_values),
        }
    }
}
