//! A [`Rollout`] as a `TrajectoryChunk` for the bus (the inverse is `learner::ingest`).

use proto::{Episode, Header, Tensor, Timeout, TrajectoryChunk, flags};

use crate::collect::Rollout;

/// Where a chunk comes from.
#[derive(Debug, Clone)]
pub struct ChunkOrigin<'a> {
    /// The run's header.
    pub header: &'a Header,
    /// Actor id.
    pub actor_id: &'a str,
    /// Sequence number (consecutive per actor).
    pub seq: u64,
    /// Weights version that acted.
    pub policy_version: u64,
    /// Global index of the first env column.
    pub env_offset: usize,
    /// Total physics divergences of the actor so far.
    pub diverged_total: u64,
}

/// Encodes a rollout; `history_len` is the policy's window (history models) or 0.
pub fn to_chunk(r: &Rollout, origin: &ChunkOrigin<'_>, history_len: usize) -> TrajectoryChunk {
    let s = &r.storage;
    let (t, n, od, ad) = (s.t, s.n, sim::OBS_DIM, sim::ACT_DIM);
    let truncated: Vec<bool> = (0..t * n).map(|i| s.episode_end[i] && !s.terminated[i]).collect();
    let mut c = TrajectoryChunk {
        header: Some(origin.header.clone()),
        actor_id: origin.actor_id.to_string(),
        seq: origin.seq,
        policy_version: origin.policy_version,
        env_offset: origin.env_offset as u32,
        n_envs: n as u32,
        steps: t as u32,
        obs: Some(Tensor::from_f32(&[t, n, od], &s.obs)),
        actions: Some(Tensor::from_f32(&[t, n, ad], &s.actions)),
        log_probs: Some(Tensor::from_f32(&[t, n], &s.log_probs)),
        values: Some(Tensor::from_f32(&[t, n], &s.values)),
        means: Some(Tensor::from_f32(&[t, n, ad], &s.means)),
        rewards: Some(Tensor::from_f32(&[t, n], &s.rewards)),
        episode_start: flags(&r.episode_start),
        terminated: flags(&s.terminated),
        truncated: flags(&truncated),
        prev_actions: Some(Tensor::from_f32(&[t, n, ad], &r.prev_actions)),
        bootstrap_values: Some(Tensor::from_f32(&[n], &r.last_values)),
        next_obs: Some(Tensor::from_f32(&[n, od], &r.next_obs)),
        sim_seconds: r.sim_seconds,
        inference_seconds: r.inference_seconds,
        diverged_total: origin.diverged_total,
        ..Default::default()
    };
    if let Some((targets, mask)) = &s.targets {
        c.targets = Some(Tensor::from_f32(&[t, n, mask.len()], targets));
        c.target_mask = Some(Tensor::from_f32(&[mask.len()], mask));
    }
    if let (Some(h), true) = (&s.history, history_len > 0) {
        let p = history_len - 1;
        let (mut obs, mut act, mut first) = (vec![0.0; n * p * od], vec![0.0; n * p * ad], vec![false; n * p]);
        for env in 0..n {
            let len = h.prefix_len[env];
            let stream = &h.streams[env];
            // Right-aligned: the valid tokens end at slot p - 1.
            for k in 0..len {
                let slot = env * p + (p - len + k);
                obs[slot * od..(slot + 1) * od].copy_from_slice(&stream.obs[k * od..(k + 1) * od]);
                act[slot * ad..(slot + 1) * ad].copy_from_slice(&stream.prev_act[k * ad..(k + 1) * ad]);
                first[slot] = stream.first[k];
            }
        }
        c.prefix_obs = Some(Tensor::from_f32(&[n, p, od], &obs));
        c.prefix_prev_act = Some(Tensor::from_f32(&[n, p, ad], &act));
        c.prefix_first = flags(&first);
        c.prefix_len = h.prefix_len.iter().map(|&l| l as u32).collect();
    }
    if let Some(rec) = &s.recurrent {
        c.h0 = Some(Tensor::from_f32(&[n, rec.hidden], &rec.h0));
        c.c0 = Some(Tensor::from_f32(&[n, rec.hidden], &rec.c0));
    }
    c.timeouts = r
        .timeouts
        .iter()
        .map(|to| Timeout {
            step: to.step as u32,
            env: to.env as u32,
            final_obs: Some(Tensor::from_f32(&[od], &to.final_obs)),
            value: to.value,
            h: to.state.as_ref().map(|(h, _)| Tensor::from_f32(&[h.len()], h)),
            c: to.state.as_ref().map(|(_, c)| Tensor::from_f32(&[c.len()], c)),
        })
        .collect();
    c.episodes = r
        .episodes
        .iter()
        .map(|(env, ep)| Episode {
            env: *env as u32,
            total_reward: ep.total_reward,
            length: ep.length,
            terminated: ep.reason.is_termination(),
            diverged: ep.reason == sim::EndReason::Diverged,
            tracking_error_xy: ep.tracking_error_xy,
            tracking_error_yaw: ep.tracking_error_yaw,
            terms: ep.terms.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        })
        .collect();
    c
}
