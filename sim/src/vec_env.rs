//! A batch of envs, each in its own rapier world, stepped in parallel on a thread pool of a
//! configured size. Every env draws from its own RNG stream derived from (run seed, env index),
//! so results do not depend on the number of threads.

use std::sync::Arc;

use rayon::prelude::*;

use crate::SimError;
use crate::config::SimConfig;
use crate::dynamics::{DynamicsPins, N_TARGETS, normalize_targets};
use crate::env::G1Env;
use crate::episode::EpisodeSummary;
use crate::obs::{ACT_DIM, OBS_DIM};
use crate::robot::RobotDescription;

/// Results of one batched control step.
#[derive(Debug, Clone, Default)]
pub struct BatchStep {
    /// Observations after the step (after auto-reset for finished envs), `n_envs * OBS_DIM`.
    pub obs: Vec<f32>,
    /// Rewards, `n_envs`.
    pub rewards: Vec<f32>,
    /// Terminations, `n_envs`.
    pub terminated: Vec<bool>,
    /// Truncations (time limit), `n_envs`.
    pub truncated: Vec<bool>,
    /// For each finished env: (env index, final observation before the reset).
    pub final_obs: Vec<(usize, [f32; OBS_DIM])>,
    /// For each finished env: (env index, episode summary).
    pub episodes: Vec<(usize, EpisodeSummary)>,
}

/// N envs and the pool that steps them.
pub struct VecEnv {
    envs: Vec<G1Env>,
    pool: rayon::ThreadPool,
    cfg: Arc<SimConfig>,
}

impl VecEnv {
    /// Creates `n_envs` envs for run `seed` on `n_threads` threads (env `i` uses stream
    /// `(seed, first_env_idx + i)`, so several processes can split one run's envs).
    pub fn new(
        cfg: SimConfig,
        n_envs: usize,
        seed: u64,
        first_env_idx: u64,
        n_threads: usize,
    ) -> Result<Self, SimError> {
        cfg.validate()?;
        let robot = Arc::new(RobotDescription::g1()?);
        let cfg = Arc::new(cfg);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n_threads.max(1))
            .thread_name(|i| format!("sim-{i}"))
            .build()
            .map_err(|e| SimError::ThreadPool(e.to_string()))?;
        let envs = pool.install(|| {
            (0..n_envs)
                .into_par_iter()
                .map(|i| G1Env::new(cfg.clone(), robot.clone(), seed, first_env_idx + i as u64))
                .collect()
        });
        Ok(Self { envs, pool, cfg })
    }

    /// Number of envs.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// The resolved config every env runs.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// The envs (read access).
    pub fn envs(&self) -> &[G1Env] {
        &self.envs
    }

    /// The envs (for pinning factors, commands and pushes in evaluation).
    pub fn envs_mut(&mut self) -> &mut [G1Env] {
        &mut self.envs
    }

    /// Current observations, `n_envs * OBS_DIM`.
    pub fn observations(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.obs().iter().copied()).collect()
    }

    /// Raw factor targets, `n_envs * N_TARGETS`.
    pub fn factor_targets(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.dynamics().targets()).collect()
    }

    /// Normalized targets (`n_envs * N_TARGETS`) and the mask shared by all envs.
    pub fn normalized_factor_targets(&self) -> (Vec<f32>, [bool; N_TARGETS]) {
        let r = &self.cfg.task.randomization;
        let mut mask = [false; N_TARGETS];
        let mut out = Vec::with_capacity(self.envs.len() * N_TARGETS);
        for e in &self.envs {
            let (n, m) = normalize_targets(&e.dynamics().targets(), r);
            out.extend(n);
            mask = m;
        }
        (out, mask)
    }

    /// Pins factors in every env (from the next episode on).
    pub fn set_pins(&mut self, pins: DynamicsPins) {
        for e in &mut self.envs {
            e.set_pins(pins);
        }
    }

    /// Sets the randomization curriculum's scale in every env (from the next episode on).
    pub fn set_randomization_scale(&mut self, scale: f32) {
        for e in &mut self.envs {
            e.set_randomization_scale(scale);
        }
    }

    /// Switches every env's pushes to the task's late regime or back (`G1Env::set_late_pushes`).
    pub fn set_late_pushes(&mut self, late: bool) {
        for e in &mut self.envs {
            e.set_late_pushes(late);
        }
    }

    /// Resets every env now.
    pub fn reset_all(&mut self) {
        self.pool.install(|| self.envs.par_iter_mut().for_each(|e| e.reset()));
    }

    /// Steps every env with its slice of `actions` (`n_envs * ACT_DIM`).
    pub fn step(&mut self, actions: &[f32]) -> BatchStep {
        assert_eq!(
            actions.len(),
            self.envs.len() * ACT_DIM,
            "actions must be n_envs * {ACT_DIM}"
        );
        let outcomes: Vec<_> = self.pool.install(|| {
            self.envs
                .par_iter_mut()
                .zip(actions.par_chunks(ACT_DIM))
                .map(|(env, a)| env.step(a))
                .collect()
        });
        let mut batch = BatchStep {
            obs: Vec::with_capacity(self.envs.len() * OBS_DIM),
            ..Default::default()
        };
        for (i, (env, out)) in self.envs.iter().zip(outcomes).enumerate() {
            batch.obs.extend_from_slice(env.obs());
            batch.rewards.push(out.reward);
            batch.terminated.push(out.terminated);
            batch.truncated.push(out.truncated);
            if let Some(f) = out.final_obs {
                batch.final_obs.push((i, f));
            }
            if let Some(ep) = out.episode {
                batch.episodes.push((i, ep));
            }
        }
        batch
    }

    /// Episodes that ended because the physics diverged, summed over envs.
    pub fn n_diverged(&self) -> u64 {
        self.envs.iter().map(|e| e.n_diverged()).sum()
    }

    /// The whole state of every env (physics, RNG streams, delay FIFOs, episode counters) as
    /// bytes, for exact resume.
    pub fn state_bytes(&self) -> Result<Vec<u8>, SimError> {
        postcard::to_stdvec(&self.envs).map_err(|e| SimError::State(e.to_string()))
    }

    /// Restores a state written by `state_bytes` for the same number of envs; the envs then
    /// continue bitwise as the saved ones would have.
    pub fn restore_state(&mut self, bytes: &[u8]) -> Result<(), SimError> {
        let mut envs: Vec<G1Env> = postcard::from_bytes(bytes).map_err(|e| SimError::State(e.to_string()))?;
        if envs.len() != self.envs.len() {
            return Err(SimError::State(format!(
                "the saved state has {} envs, this batch {}",
                envs.len(),
                self.envs.len()
            )));
        }
        let robot = self.envs.first().map(|e| e.robot().clone());
        for env in &mut envs {
            env.attach(self.cfg.clone(), robot.clone().unwrap_or_else(crate::robot::bundled_g1));
        }
        self.envs = envs;
        Ok(())
    }
}
