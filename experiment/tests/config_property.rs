//! A property over configurations: whatever the values of the numeric keys within a bounded
//! generator (n_envs <= 16, rollout_len <= 8, every model kind, values in range and out of it:
//! zero, negative, huge, infinite, NaN), `dynamite train` either refuses the configuration with
//! an error naming a key, or trains an iteration and writes a checkpoint that
//! loads back (finite weights). Never a panic, never a run that trains on NaN.

use std::path::Path;

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The generator: each key with the values it may take (the first ones valid for the small
/// models below, the others out of range).
const KEYS: &[(&str, &[&str])] = &[
    ("ppo.n_envs", &["4", "8", "16", "0", "3"]),
    ("ppo.rollout_len", &["4", "8", "1", "0"]),
    ("ppo.minibatches", &["1", "2", "4", "0", "5"]),
    ("ppo.epochs", &["1", "2", "0"]),
    ("ppo.learning_rate", &["0.001", "0.0001", "0.0", "-0.001", "inf", "nan"]),
    ("ppo.entropy_coef", &["0.01", "0.0", "1000000.0", "-1.0", "nan"]),
    ("ppo.value_coef", &["1.0", "0.5", "-1.0", "inf"]),
    ("ppo.clip", &["0.2", "0.9", "0.0", "-0.2", "nan"]),
    ("ppo.max_grad_norm", &["1.0", "100.0", "0.0", "-1.0", "inf"]),
    ("ppo.gamma", &["0.99", "0.5", "1.5", "-0.1", "nan"]),
    ("ppo.lambda", &["0.95", "1.0", "2.0", "-1.0"]),
    ("ppo.desired_kl", &["0.01", "1.0", "0.0", "nan"]),
    ("ppo.aux_weight", &["0.1", "10.0", "-0.1", "inf"]),
    ("model.init_log_std", &["0.0", "-2.0", "nan", "inf"]),
    ("model.d_model", &["16", "8", "0"]),
    ("model.n_heads", &["1", "2", "0", "3"]),
    ("model.ff_dim", &["16", "0"]),
    ("model.history_len", &["2", "4", "0"]),
    ("model.hidden", &["[16]", "[8, 8]", "[0]", "[]"]),
    ("model.head_hidden", &["16", "0"]),
    ("model.head_layers", &["[16]", "[8, 8]", "[0]", "[]"]),
    ("model.heads", &["\"pooled\"", "\"obs_pooled\"", "\"obs_latent\""]),
    ("train.checkpoint_every", &["1", "0"]),
    ("train.sim_threads", &["1", "0"]),
];

const MODELS: &[&str] = &["mlp", "lstm", "transformer", "dynamite"];

/// Small models and one iteration unless a case sets otherwise.
const BASE: &[&str] = &[
    "ppo.n_envs=8",
    "ppo.rollout_len=4",
    "ppo.minibatches=2",
    "ppo.epochs=1",
    "model.d_model=16",
    "model.n_heads=2",
    "model.ff_dim=16",
    "model.head_hidden=16",
    // The `lstm` preset's heads are 256-256-128; small ones unless the draw sets others.
    "model.head_layers=[16]",
    "model.history_len=2",
    "model.hidden=[16]",
    "train.iterations=1",
    "train.minutes=0",
    "train.sim_threads=1",
];

/// One case: a model preset and `key=value` overrides on top of `BASE`.
fn case(rng: &mut ChaCha8Rng) -> (String, Vec<(String, String)>) {
    let model = MODELS.choose(rng).expect("models").to_string();
    let mut set = Vec::new();
    for (key, values) in KEYS {
        if rng.random_bool(0.1) {
            set.push((key.to_string(), values.choose(rng).expect("values").to_string()));
        }
    }
    (model, set)
}

fn layers(model: &str, set: &[(String, String)]) -> spec::Layers {
    let mut overrides: Vec<String> = BASE.iter().map(|s| s.to_string()).collect();
    overrides.extend(set.iter().map(|(k, v)| format!("{k}={v}")));
    spec::Layers {
        task: "flat".into(),
        gains: "train".into(),
        rewards: "isaaclab".into(),
        model: model.into(),
        config: None,
        overrides,
    }
}

fn loads_back(runs: &Path, run: &str, layers: &spec::Layers) -> anyhow::Result<()> {
    let ckpt = learner::latest_checkpoint(&runs.join(run).join("ckpt"))?
        .ok_or_else(|| anyhow::anyhow!("no checkpoint written"))?;
    let layout = spec::obs_layout();
    policy::checkpoint::load_model(&ckpt, &layout, Some(&layers.sim_identity()), &candle_core::Device::Cpu)?;
    Ok(())
}

#[test]
fn any_generated_configuration_is_refused_naming_a_key_or_trains_to_a_loadable_checkpoint() {
    let runs = std::env::temp_dir().join(format!("dynamite-config-property-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&runs);
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let (mut refused, mut trained) = (0, 0);
    for i in 0..60 {
        let (model, set) = case(&mut rng);
        let layers = layers(&model, &set);
        let shown = format!("{model} {set:?}");
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            experiment::train::run(&experiment::train::TrainRun {
                layers: layers.clone(),
                runs_dir: runs.clone(),
                run: format!("case{i}"),
                resume: false,
                build: "test".into(),
            })
        }));
        match outcome {
            Err(_) => panic!("case {i} ({shown}) panicked"),
            Ok(Err(e)) => {
                let err = format!("{e:#}");
                // The key at fault may be one the case left at `BASE` (n_envs = 3 makes the
                // base's two minibatches uneven): any key of the generator counts.
                assert!(
                    KEYS.iter()
                        .any(|(k, _)| err.contains(&format!("`{k}`")) || err.contains(&format!("`{k}["))),
                    "case {i} ({shown}) was refused without naming a key: {err}"
                );
                refused += 1;
            }
            Ok(Ok(())) => {
                loads_back(&runs, &format!("case{i}"), &layers)
                    .unwrap_or_else(|e| panic!("case {i} ({shown}) trained to a checkpoint that does not load: {e:#}"));
                trained += 1;
            }
        }
    }
    // The generator is useful only if it reaches both outcomes often.
    assert!(refused >= 10 && trained >= 5, "{refused} refused, {trained} trained");
    let _ = std::fs::remove_dir_all(&runs);
}
