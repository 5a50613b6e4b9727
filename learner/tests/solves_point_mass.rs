//! PPO end to end on a small continuous-control problem: a 1-D point under velocity control
//! must learn to drive itself to the origin (x' = x + 0.1 a, reward 1 - |x'|). Episodes end in a
//! time-out after 10 steps, the time is not observed, the episodes start staggered and a rollout
//! is 16 steps long, so time-outs fall inside rollouts. A time-out must bootstrap from the value
//! of its final observation: the value of standing at the origin is then 1 / (1 - gamma) = 10,
//! while treating time-outs as terminal would teach ~4 (the mean truncated return).
#![allow(clippy::needless_range_loop)] // index loops over parallel arrays read clearer here
use candle_core::{Device, Tensor};
use learner::{Adam, AdamParams, PpoConfig, ppo_update, to_batch};
use policy::gaussian::log_prob;
use policy::{ActorCritic, ObsNormalizer, PolicyConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rollout::RolloutStorage;

const N: usize = 64;
/// Episode length (steps).
const T: usize = 10;
/// Rollout length: not a multiple of the episode length.
const ROLLOUT: usize = 16;
const GAMMA: f32 = 0.9;

struct Points {
    x: Vec<f32>,
    t: Vec<usize>,
}

impl Points {
    /// The position only: the time within the episode is not observed.
    fn obs(&self) -> Vec<f32> {
        self.x.clone()
    }
}

fn forward(model: &ActorCritic, obs: &[f32]) -> (Vec<f32>, Vec<f32>, Tensor) {
    let x = Tensor::from_vec(obs.to_vec(), (obs.len(), 1), &Device::Cpu).expect("shape");
    let out = model.forward(&x).expect("forward");
    (
        out.mean.flatten_all().and_then(|t| t.to_vec1()).expect("mean"),
        out.value.to_vec1().expect("value"),
        out.mean,
    )
}

/// Mean reward per step of the deterministic (mean-action) policy from fixed starts.
fn greedy_score(model: &ActorCritic) -> f32 {
    let mut p = Points {
        x: (0..N).map(|i| -1.0 + 2.0 * i as f32 / (N - 1) as f32).collect(),
        t: vec![0; N],
    };
    let mut total = 0.0;
    for _ in 0..T {
        let (mean, _, _) = forward(model, &p.obs());
        for i in 0..N {
            p.x[i] += 0.1 * mean[i].clamp(-3.0, 3.0);
            total += 1.0 - p.x[i].abs();
            p.t[i] += 1;
        }
    }
    total / (N * T) as f32
}

#[test]
fn ppo_learns_to_drive_a_point_mass_to_the_origin_and_bootstraps_time_outs() {
    let cfg = PpoConfig {
        n_envs: N,
        rollout_len: ROLLOUT,
        minibatches: 2,
        epochs: 5,
        gamma: GAMMA,
        ..Default::default()
    };
    let pcfg = PolicyConfig {
        obs_dim: 1,
        act_dim: 1,
        hidden: vec![32, 32],
        ..Default::default()
    };
    let model = ActorCritic::new(&pcfg, 1, &Device::Cpu).expect("model");
    let mut adam = Adam::new(model.named_vars(), AdamParams::default()).expect("adam");
    let identity = ObsNormalizer::new(1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut lr = cfg.learning_rate;
    let before = greedy_score(&model);
    let mut p = Points {
        x: (0..N).map(|_| rng.random_range(-1.0..1.0)).collect(),
        // Staggered: the envs' episodes end at different steps of a rollout.
        t: (0..N).map(|i| i % T).collect(),
    };
    let mut timeouts_inside = 0;
    for _ in 0..80 {
        let mut storage = RolloutStorage::new(ROLLOUT, N, 1, 1);
        for step in 0..ROLLOUT {
            let obs = p.obs();
            let (mean, values, mean_t) = forward(&model, &obs);
            let std = model.log_std().exp().and_then(|t| t.to_vec1::<f32>()).expect("std")[0];
            let actions: Vec<f32> = mean
                .iter()
                .map(|m| m + std * rng.sample::<f32, _>(StandardNormal))
                .collect();
            let a = Tensor::from_vec(actions.clone(), (N, 1), &Device::Cpu).expect("shape");
            let lp: Vec<f32> = log_prob(&mean_t, model.log_std(), &a)
                .and_then(|t| t.to_vec1())
                .expect("lp");
            storage.push_step(&obs, &actions, &lp, &values, &mean);
            let mut final_obs = Vec::new();
            let mut rewards = vec![0.0; N];
            for i in 0..N {
                p.x[i] += 0.1 * actions[i].clamp(-3.0, 3.0);
                rewards[i] = 1.0 - p.x[i].abs();
                p.t[i] += 1;
                if p.t[i] == T {
                    final_obs.push(p.x[i]);
                    timeouts_inside += usize::from(step + 1 < ROLLOUT);
                }
            }
            let final_values = if final_obs.is_empty() {
                vec![]
            } else {
                forward(&model, &final_obs).1
            };
            let mut k = 0;
            for i in 0..N {
                let timeout = p.t[i] == T;
                let tv = if timeout { final_values[k] } else { 0.0 };
                k += usize::from(timeout);
                storage.set_outcome(i, rewards[i], false, timeout, tv);
                if timeout {
                    p.x[i] = rng.random_range(-1.0..1.0);
                    p.t[i] = 0;
                }
            }
        }
        let last = forward(&model, &p.obs()).1;
        let log_std: Vec<f32> = model.log_std().to_vec1().expect("log std");
        let batch = to_batch(&storage, &identity, &last, &log_std, &cfg).expect("batch");
        lr = ppo_update(&model, &mut adam, &batch, &cfg, lr, &mut rng)
            .expect("update")
            .learning_rate;
    }
    let after = greedy_score(&model);
    assert!(timeouts_inside > 0, "time-outs fall inside rollouts");
    assert!(
        after > before && after > 0.75,
        "mean reward per step: before {before}, after {after}"
    );
    let v_origin = forward(&model, &[0.0]).1[0];
    let bootstrapped = 1.0 / (1.0 - GAMMA);
    assert!(
        (v_origin - bootstrapped).abs() < 0.25 * bootstrapped,
        "the value of holding the origin is {v_origin}, not 1 / (1 - gamma) = {bootstrapped}: time-outs \
         are not bootstrapped"
    );
}

/// A rollout whose rewards are finite but huge (3e38: their returns overflow) makes every
/// minibatch's loss non-finite: each is skipped and counted, and the weights stay finite and
/// unchanged, so that a poisoned batch cannot ruin the run.
#[test]
fn a_batch_with_a_non_finite_loss_is_skipped_and_counted_and_leaves_the_weights_alone() {
    let cfg = PpoConfig {
        n_envs: N,
        rollout_len: ROLLOUT,
        minibatches: 2,
        epochs: 3,
        ..Default::default()
    };
    let pcfg = PolicyConfig {
        obs_dim: 1,
        act_dim: 1,
        hidden: vec![8],
        ..Default::default()
    };
    let model = ActorCritic::new(&pcfg, 1, &Device::Cpu).expect("model");
    let mut adam = Adam::new(model.named_vars(), AdamParams::default()).expect("adam");
    let weights = |m: &ActorCritic| -> Vec<Vec<f32>> {
        m.named_vars()
            .into_iter()
            .map(|(_, v)| v.as_tensor().flatten_all().and_then(|t| t.to_vec1()).expect("weights"))
            .collect()
    };
    let before = weights(&model);
    let mut storage = RolloutStorage::new(ROLLOUT, N, 1, 1);
    let obs = vec![0.5; N];
    let (mean, values, _) = forward(&model, &obs);
    for _ in 0..ROLLOUT {
        storage.push_step(&obs, &mean, &vec![0.0; N], &values, &mean);
        for i in 0..N {
            storage.set_outcome(i, 3e38, false, false, 0.0);
        }
    }
    let last = forward(&model, &obs).1;
    let log_std: Vec<f32> = model.log_std().to_vec1().expect("log std");
    let batch = to_batch(&storage, &ObsNormalizer::new(1), &last, &log_std, &cfg).expect("batch");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let stats = ppo_update(&model, &mut adam, &batch, &cfg, cfg.learning_rate, &mut rng).expect("update");
    assert_eq!(stats.skipped_nonfinite, 6, "3 epochs x 2 minibatches skipped");
    assert_eq!(
        stats.learning_rate, cfg.learning_rate,
        "the rate did not adapt to a NaN KL"
    );
    assert_eq!(weights(&model), before, "no step was taken");
}

#[test]
fn the_trainer_takes_the_late_entropy_coefficient_once_the_curriculum_reaches_its_scale() {
    let ppo = PpoConfig {
        n_envs: N,
        rollout_len: ROLLOUT,
        minibatches: 2,
        epochs: 1,
        late_entropy: Some(learner::ppo::LateEntropy {
            coef: 0.002,
            from_scale: 0.9,
        }),
        ..Default::default()
    };
    let setup = learner::TrainerSetup {
        model: PolicyConfig {
            obs_dim: 1,
            act_dim: 1,
            hidden: vec![8],
            ..Default::default()
        },
        ppo,
        seed: 1,
        sim_preset: "point/mass/test".into(),
        obs_layout: vec!["x".into()],
    };
    let mut trainer = learner::Trainer::new(setup).expect("trainer");
    let mut coef_at = |scale: f32| {
        let mut storage = RolloutStorage::new(ROLLOUT, N, 1, 1);
        let obs = vec![0.5; N];
        let (mean, values, _) = forward(trainer.model(), &obs);
        for _ in 0..ROLLOUT {
            storage.push_step(&obs, &mean, &vec![0.0; N], &values, &mean);
            for i in 0..N {
                storage.set_outcome(i, 0.5, false, false, 0.0);
            }
        }
        let last = forward(trainer.model(), &obs).1;
        trainer
            .update(&storage, &last, scale)
            .expect("update")
            .stats
            .entropy_coef
    };
    assert_eq!(coef_at(0.0), 0.01, "nominal dynamics: the early coefficient");
    assert_eq!(coef_at(0.85), 0.01);
    assert_eq!(coef_at(0.9), 0.002, "from the scale on: the late one");
    assert_eq!(coef_at(1.0), 0.002);
}
