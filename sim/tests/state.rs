//! Exact resume of the simulation: an env batch restored from its saved state continues bitwise
//! as the original does, through falls, resets, pushes and randomized dynamics.

use rand::{Rng, SeedableRng};
use sim::config::SimConfig;
use sim::{ACT_DIM, VecEnv};

/// The study's `randomized` task: every dynamics factor drawn per episode, random pushes.
fn randomized() -> SimConfig {
    let overlay = include_str!("../../presets/tasks/randomized.toml");
    SimConfig {
        task: toml::from_str::<toml::Table>(overlay)
            .ok()
            .and_then(|t| t.get("task").cloned())
            .and_then(|t| t.try_into().ok())
            .expect("the randomized preset parses as a task"),
        ..SimConfig::default()
    }
}

fn actions(rng: &mut rand_chacha::ChaCha8Rng, n_envs: usize) -> Vec<f32> {
    (0..n_envs * ACT_DIM).map(|_| rng.random_range(-1.5..1.5)).collect()
}

#[test]
fn a_restored_env_batch_continues_bitwise_like_the_original() {
    let n_envs = 3;
    let mut original = VecEnv::new(randomized(), n_envs, 7, 0, 1).expect("env batch");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut episodes_before = 0;
    // Large random actions: the robots fall, so the batch has been reset (worlds rebuilt)
    // before the snapshot, and one was reset on the very last step before it.
    for _ in 0..260 {
        episodes_before += original.step(&actions(&mut rng, n_envs)).episodes.len();
    }
    assert!(
        episodes_before >= n_envs,
        "only {episodes_before} episodes ended before the snapshot"
    );
    let bytes = original.state_bytes().expect("state");
    // A batch of another seed, restored: its own streams must be replaced too.
    let mut restored = VecEnv::new(randomized(), n_envs, 99, 0, 1).expect("env batch");
    restored.restore_state(&bytes).expect("restore");
    assert_eq!(restored.observations(), original.observations());
    let mut episodes_after = 0;
    for step in 0..300 {
        let a = actions(&mut rng, n_envs);
        let (x, y) = (original.step(&a), restored.step(&a));
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.obs), bits(&y.obs), "observations differ at step {step}");
        assert_eq!(bits(&x.rewards), bits(&y.rewards), "rewards differ at step {step}");
        assert_eq!(
            (x.terminated, x.truncated),
            (y.terminated, y.truncated),
            "ends differ at step {step}"
        );
        episodes_after += x.episodes.len();
    }
    assert!(episodes_after >= 1, "no episode ended after the restore");
    assert_eq!(restored.n_diverged(), original.n_diverged());
}

#[test]
fn a_state_for_another_batch_size_or_garbage_is_refused() {
    let a = VecEnv::new(SimConfig::default(), 2, 1, 0, 1).expect("env batch");
    let mut b = VecEnv::new(SimConfig::default(), 3, 1, 0, 1).expect("env batch");
    let err = b
        .restore_state(&a.state_bytes().expect("state"))
        .expect_err("size mismatch");
    assert!(err.to_string().contains("2 envs"), "{err}");
    assert!(b.restore_state(&[1, 2, 3, 250]).is_err());
}
