//! An exported policy of every model kind runs in a maintained ONNX runtime (tract, pure Rust)
//! and gives the candle model's action means (the history and recurrent models over 1,000-step
//! runs with resets, fed as the deployment spec says); the spec says what training used and
//! reads back the same.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use policy::checkpoint::{MODEL_FORMAT_VERSION, ModelMeta, save_model};
use policy::{ActorCritic, ObsNormalizer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tract_onnx::prelude::*;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dynamite-export-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

fn layers(model: &str) -> spec::Layers {
    spec::Layers {
        task: "flat".into(),
        gains: "train".into(),
        rewards: "isaaclab".into(),
        model: model.into(),
        config: None,
        overrides: Vec::new(),
    }
}

/// A checkpoint of a freshly initialized `model` with a normalizer that has seen data, and its
/// run's `config.toml`, in `dir`; returns the stem.
fn checkpoint(dir: &Path, model: &str) -> PathBuf {
    checkpoint_with(dir, model, &[])
}

/// [`checkpoint`] with `--set` overrides of the model's configuration.
fn checkpoint_with(dir: &Path, model: &str, overrides: &[&str]) -> PathBuf {
    let mut layers = layers(model);
    layers.overrides = overrides.iter().map(|o| o.to_string()).collect();
    let mut cfg = layers.resolve_run().expect("config");
    // Action means of order 1 (not the 0.01 of a fresh policy), so that the tolerance is tight.
    cfg.model.output_gain = 1.0;
    let net = ActorCritic::new(&cfg.model, 3, &Device::Cpu).expect("model");
    let mut normalizer = ObsNormalizer::new(cfg.model.obs_dim);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let data: Vec<f32> = (0..256 * cfg.model.obs_dim)
        .map(|i| rng.random_range(-2.0..2.0) * (1.0 + (i % 7) as f32))
        .collect();
    normalizer.update(&data);
    let meta = ModelMeta {
        format_version: MODEL_FORMAT_VERSION,
        policy_version: 42,
        policy: cfg.model.clone(),
        normalizer,
        obs_layout: spec::obs_layout(),
        sim_preset: layers.sim_identity(),
        weights_crc32: None,
    };
    std::fs::create_dir_all(dir.join("ckpt")).expect("ckpt dir");
    let stem = dir.join("ckpt").join("v000042");
    save_model(&stem, &net, &meta).expect("save");
    std::fs::write(dir.join("config.toml"), cfg.to_toml().expect("toml")).expect("config");
    stem
}

/// The candle model's action means for raw observations `obs` (`n` rows).
fn candle_means(stem: &Path, obs: &[f32], n: usize) -> Vec<f32> {
    let (model, meta) = policy::checkpoint::load_model(stem, &spec::obs_layout(), None, &Device::Cpu).expect("load");
    let mut x = obs.to_vec();
    meta.normalizer.normalize_slice(&mut x);
    let x = Tensor::from_vec(x, (n, meta.policy.obs_dim), &Device::Cpu).expect("tensor");
    model
        .forward(&x)
        .expect("forward")
        .mean
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .expect("means")
}

/// The ONNX model's action means, run by tract.
fn onnx_means(file: &Path, obs: &[f32], n: usize, obs_dim: usize) -> Vec<f32> {
    let model = tract_onnx::onnx()
        .model_for_path(file)
        .expect("tract reads the file")
        .with_input_fact(0, f32::fact([n, obs_dim]).into())
        .expect("input fact")
        .into_optimized()
        .expect("optimizes")
        .into_runnable()
        .expect("runnable");
    let input: tract_onnx::prelude::Tensor = tract_ndarray::Array2::from_shape_vec((n, obs_dim), obs.to_vec())
        .expect("array")
        .into();
    let out = model.run(tvec!(input.into())).expect("runs");
    out[0].to_array_view::<f32>().expect("f32").iter().copied().collect()
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn observations(n: usize, dim: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * dim).map(|_| rng.random_range(-3.0..3.0)).collect()
}

#[test]
fn an_exported_mlp_gives_the_candle_action_means_in_tract() {
    let dir = scratch("mlp");
    let stem = checkpoint(&dir, "mlp");
    let out = dir.join("export");
    let config = export::config_beside(&stem).expect("config found in the run directory");
    let done = export::export(&stem, &config, &out).expect("exports");
    let n = 256;
    let obs = observations(n, 48, 9);
    let err = max_abs_diff(&candle_means(&stem, &obs, n), &onnx_means(&done.onnx, &obs, n, 48));
    println!("MLP: max |candle - tract| = {err:e} over {n} observations");
    assert!(err <= 1e-5, "max abs error {err}");
}

/// The walking policy committed with the project exports and runs the same in tract, on the
/// observations of a real episode.
#[test]
fn the_committed_walking_mlp_exports_and_matches_on_a_real_episode() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let stem = root.join("docs/checkpoints/flat-mlp/best");
    let dir = scratch("walking");
    let config = export::config_beside(&stem).expect("the committed config");
    let done = export::export(&stem, &config, &dir).expect("exports");
    assert!(
        done.deploy.checkpoint.format_version < 3,
        "the file's own version, not the migrated one"
    );
    let cfg = layers("mlp").resolve().expect("sim config");
    let mut env = sim::G1Env::new(std::sync::Arc::new(cfg), sim::robot::bundled_g1(), 11, 0);
    let mut obs = Vec::new();
    let mut o = env.obs().to_vec();
    let (model, meta) = policy::checkpoint::load_model(&stem, &spec::obs_layout(), None, &Device::Cpu).expect("load");
    for _ in 0..200 {
        obs.extend_from_slice(&o);
        let mut x = o.clone();
        meta.normalizer.normalize_slice(&mut x);
        let x = Tensor::from_vec(x, (1, 48), &Device::Cpu).expect("tensor");
        let a: Vec<f32> = model
            .forward(&x)
            .expect("forward")
            .mean
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .expect("a");
        env.step(&a);
        o = env.obs().to_vec();
    }
    let n = obs.len() / 48;
    let err = max_abs_diff(&candle_means(&stem, &obs, n), &onnx_means(&done.onnx, &obs, n, 48));
    println!("walking MLP: max |candle - tract| = {err:e} over a {n}-step episode");
    assert!(err <= 1e-5, "max abs error {err}");
}

#[test]
fn the_deploy_spec_carries_the_training_facts_and_reads_back() {
    let dir = scratch("spec");
    let stem = checkpoint(&dir, "mlp");
    let done = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect("exports");
    let text = std::fs::read_to_string(&done.spec).expect("deploy.json");
    let back: export::DeploySpec = serde_json::from_str(&text).expect("reads back");
    assert_eq!(back, done.deploy);
    let s = &back;
    assert_eq!(s.format, export::deploy::DEPLOY_FORMAT);
    assert_eq!(s.model.kind, "mlp");
    assert_eq!(s.checkpoint.policy_version, 42);
    let names: Vec<&str> = s.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, sim::robot::JOINT_NAMES);
    // The training preset (unitree_rl_gym's G1 gains and pose).
    let knee = &s.joints[3];
    assert_eq!(
        (knee.kp_nm_per_rad, knee.kd_nm_s_per_rad, knee.default_angle_rad),
        (150.0, 4.0, 0.3)
    );
    assert_eq!((s.action.scale, s.control.decimation), (0.25, 4));
    assert!((s.control.policy_dt_s - 0.02).abs() < 1e-6);
    let ranges: Vec<[usize; 2]> = s.observation.terms.iter().map(|t| t.range).collect();
    assert_eq!(ranges.first(), Some(&[0, 3]));
    assert_eq!(ranges.last(), Some(&[36, 48]));
    assert!(
        s.observation.terms.iter().all(|t| t.unit != "?"),
        "every term described"
    );
}

#[test]
fn a_checkpoint_of_an_unknown_format_is_refused_with_a_clear_error() {
    let dir = scratch("format");
    let stem = checkpoint(&dir, "mlp");
    let sidecar = stem.with_extension("json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&sidecar).expect("sidecar")).expect("json");
    meta["format_version"] = 99.into();
    std::fs::write(&sidecar, meta.to_string()).expect("write");
    let err = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect_err("unknown format");
    assert!(format!("{err:#}").contains("format version 99"), "{err:#}");
}

/// A tract plan of an exported file with the given input shapes.
fn plan(file: &Path, shapes: &[Vec<usize>]) -> TypedRunnableModel<TypedModel> {
    let mut model = tract_onnx::onnx().model_for_path(file).expect("tract reads the file");
    for (i, shape) in shapes.iter().enumerate() {
        model = model
            .with_input_fact(i, f32::fact(shape.clone()).into())
            .expect("input fact");
    }
    model
        .into_optimized()
        .expect("optimizes")
        .into_runnable()
        .expect("runnable")
}

fn tract_tensor(shape: &[usize], data: &[f32]) -> TValue {
    tract_ndarray::ArrayD::from_shape_vec(shape.to_vec(), data.to_vec())
        .expect("array")
        .into_tensor()
        .into()
}

fn values(t: &TValue) -> Vec<f32> {
    t.to_array_view::<f32>().expect("f32").iter().copied().collect()
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().and_then(|t| t.to_vec1()).expect("values")
}

/// An env of the flat task with 2 s episodes, so that a 1,000-step run crosses resets.
fn short_episodes() -> sim::G1Env {
    let mut cfg = layers("mlp").resolve().expect("sim config");
    cfg.task.episode_length_s = 2.0;
    sim::G1Env::new(std::sync::Arc::new(cfg), sim::robot::bundled_g1(), 13, 0)
}

/// An exported LSTM, stepped by tract with its own state over a 1,000-step run with resets
/// (driven by the candle model's actions), gives the candle model's action means; the state is
/// zeroed at each reset, as the spec says. The study's heads: h_t through one layer of 128.
#[test]
fn an_exported_lstm_tracks_the_candle_model_over_a_thousand_steps_with_resets() {
    lstm_tracks_the_candle_model("pooled", &["model.head_layers=[128]"]);
}

/// The same for an LSTM whose heads read `[o_t ; h_t]` through hidden layers of their own.
#[test]
fn an_exported_lstm_with_obs_pooled_deeper_heads_tracks_the_candle_model() {
    lstm_tracks_the_candle_model("obs_pooled", &["model.head_layers=[64, 32]"]);
}

fn lstm_tracks_the_candle_model(heads: &str, overrides: &[&str]) {
    let dir = scratch(&format!("lstm-{heads}"));
    let heads_set = format!("model.heads=\"{heads}\"");
    let sets: Vec<&str> = std::iter::once(heads_set.as_str())
        .chain(overrides.iter().copied())
        .collect();
    let stem = checkpoint_with(&dir, "lstm", &sets);
    let done = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect("exports");
    let (model, meta) = policy::checkpoint::load_model(&stem, &spec::obs_layout(), None, &Device::Cpu).expect("load");
    let h = meta.policy.d_model;
    let onnx = plan(&done.onnx, &[vec![1, 48], vec![1, 12], vec![1, h], vec![1, h]]);
    let mut env = short_episodes();
    let (mut prev, mut hc, mut tract_hc) = (
        vec![0.0; 12],
        (vec![0.0; h], vec![0.0; h]),
        (vec![0.0; h], vec![0.0; h]),
    );
    let (mut err, mut resets) = (0.0f32, 0);
    for _ in 0..1000 {
        let o = env.obs().to_vec();
        let mut x = o.clone();
        meta.normalizer.normalize_slice(&mut x);
        let t = |d: &[f32], shape: &[usize]| Tensor::from_vec(d.to_vec(), shape, &Device::Cpu).expect("tensor");
        let out = model
            .forward_input(&policy::PolicyInput::Sequence {
                obs: t(&x, &[1, 1, 48]),
                prev_act: t(&prev, &[1, 1, 12]),
                first: t(&[0.0], &[1, 1]),
                h0: t(&hc.0, &[1, h]),
                c0: t(&hc.1, &[1, h]),
            })
            .expect("forward");
        let mean = to_vec(&out.mean);
        let (hn, cn) = out.state.expect("an LSTM returns its state");
        hc = (to_vec(&hn), to_vec(&cn));
        let res = onnx
            .run(tvec!(
                tract_tensor(&[1, 48], &o),
                tract_tensor(&[1, 12], &prev),
                tract_tensor(&[1, h], &tract_hc.0),
                tract_tensor(&[1, h], &tract_hc.1)
            ))
            .expect("runs");
        err = err.max(max_abs_diff(&mean, &values(&res[0])));
        tract_hc = (values(&res[1]), values(&res[2]));
        let step = env.step(&mean);
        if step.episode.is_some() {
            resets += 1;
            prev = vec![0.0; 12];
            hc = (vec![0.0; h], vec![0.0; h]);
            tract_hc = (vec![0.0; h], vec![0.0; h]);
        } else {
            prev = mean;
        }
    }
    assert_eq!(
        meta.policy.head_input().name(),
        heads,
        "the checkpoint says what the heads read"
    );
    println!("LSTM ({heads} heads): max |candle - tract| = {err:e} over 1000 steps, {resets} resets");
    assert!(resets >= 3, "{resets} resets");
    assert!(err <= 1e-5, "max abs error {err}");
}

/// An exported history model (Transformer or DynaMITE), fed the episode's token window by a
/// deploy loop that follows the spec, gives the candle model's action means (and DynaMITE's
/// latent) over a 1,000-step run with resets; windows shorter than L after each reset exercise
/// the mask.
fn history_model_tracks_the_candle_model(kind: &str) {
    let dir = scratch(kind);
    let stem = checkpoint(&dir, kind);
    let done = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect("exports");
    let (model, meta) = policy::checkpoint::load_model(&stem, &spec::obs_layout(), None, &Device::Cpu).expect("load");
    let l = done.deploy.model.history_len;
    assert_eq!(l, meta.policy.history_len);
    let onnx = plan(&done.onnx, &[vec![1, l, 48], vec![1, l, 12], vec![1, l]]);
    let mut env = short_episodes();
    let mut tokens: Vec<(Vec<f32>, Vec<f32>)> = Vec::new();
    let mut prev = vec![0.0; 12];
    let (mut err, mut latent_err, mut resets) = (0.0f32, 0.0f32, 0);
    for _ in 0..1000 {
        tokens.push((env.obs().to_vec(), prev.clone()));
        let recent = &tokens[tokens.len().saturating_sub(l)..];
        let pad = l - recent.len();
        let (mut obs, mut act, mut mask) = (vec![0.0; pad * 48], vec![0.0; pad * 12], vec![0.0; pad]);
        for (o, a) in recent {
            obs.extend_from_slice(o);
            act.extend_from_slice(a);
            mask.push(1.0);
        }
        let mut normalized = obs.clone();
        meta.normalizer.normalize_slice(&mut normalized);
        let t = |d: &[f32], shape: &[usize]| Tensor::from_vec(d.to_vec(), shape, &Device::Cpu).expect("tensor");
        let out = model
            .forward_input(&policy::PolicyInput::History {
                obs: t(&normalized, &[1, l, 48]),
                prev_act: t(&act, &[1, l, 12]),
                mask: t(&mask, &[1, l]),
            })
            .expect("forward");
        let mean = to_vec(&out.mean);
        let res = onnx
            .run(tvec!(
                tract_tensor(&[1, l, 48], &obs),
                tract_tensor(&[1, l, 12], &act),
                tract_tensor(&[1, l], &mask)
            ))
            .expect("runs");
        err = err.max(max_abs_diff(&mean, &values(&res[0])));
        if kind == "dynamite" {
            let z = to_vec(out.features.as_ref().expect("DynaMITE's latent"));
            latent_err = latent_err.max(max_abs_diff(&z, &values(&res[1])));
        }
        let step = env.step(&mean);
        if step.episode.is_some() {
            resets += 1;
            tokens.clear();
            prev = vec![0.0; 12];
        } else {
            prev = mean;
        }
    }
    println!("{kind}: max |candle - tract| = {err:e} (latent {latent_err:e}) over 1000 steps, {resets} resets");
    assert!(resets >= 3, "{resets} resets");
    assert!(err <= 1e-5, "max abs error {err}");
    assert!(latent_err <= 1e-5, "max abs latent error {latent_err}");
}

#[test]
fn an_exported_transformer_tracks_the_candle_model_over_a_thousand_steps_with_resets() {
    history_model_tracks_the_candle_model("transformer");
}

#[test]
fn an_exported_dynamite_tracks_the_candle_model_over_a_thousand_steps_with_resets() {
    history_model_tracks_the_candle_model("dynamite");
}

/// The deploy spec names each kind's graph interface, in the graph's own order.
#[test]
fn the_deploy_spec_names_each_kinds_inputs_and_outputs() {
    for (kind, inputs, outputs) in [
        ("mlp", vec!["obs"], vec!["action_mean"]),
        (
            "lstm",
            vec!["obs", "prev_action", "h_in", "c_in"],
            vec!["action_mean", "h_out", "c_out"],
        ),
        (
            "transformer",
            vec!["obs_history", "prev_action_history", "mask"],
            vec!["action_mean"],
        ),
        (
            "dynamite",
            vec!["obs_history", "prev_action_history", "mask"],
            vec!["action_mean", "latent"],
        ),
    ] {
        let dir = scratch(&format!("io-{kind}"));
        let stem = checkpoint(&dir, kind);
        let done = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect("exports");
        let names = |t: &[export::deploy::TensorSpec]| t.iter().map(|t| t.name.clone()).collect::<Vec<_>>();
        assert_eq!(names(&done.deploy.model.inputs), inputs, "{kind}");
        assert_eq!(names(&done.deploy.model.outputs), outputs, "{kind}");
        let graph = tract_onnx::onnx().proto_model_for_path(&done.onnx).expect("reads");
        let graph = graph.graph.expect("a graph");
        let in_graph: Vec<String> = graph.input.iter().map(|i| i.name.clone()).collect();
        let out_graph: Vec<String> = graph.output.iter().map(|i| i.name.clone()).collect();
        assert_eq!(in_graph, inputs, "{kind}: the graph's inputs");
        assert_eq!(out_graph, outputs, "{kind}: the graph's outputs");
    }
}

/// A deploy loop that reads only the deploy spec builds the project's observations: on the
/// recorded states of a walking episode (noise off), assembling each term from the robot's state
/// as the spec defines it (its range, frame and reference) reproduces the env's observation.
#[test]
fn a_builder_reading_only_the_deploy_spec_reproduces_the_observations() {
    use rapier3d::prelude::Vector;
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let stem = root.join("docs/checkpoints/flat-mlp/best");
    let dir = scratch("obs-parity");
    let done = export::export(&stem, &export::config_beside(&stem).expect("config"), &dir).expect("exports");
    let spec = &done.deploy;
    let mut cfg = layers("mlp").resolve().expect("sim config");
    cfg.task.observation.noise = false;
    let mut env = sim::G1Env::new(std::sync::Arc::new(cfg), sim::robot::bundled_g1(), 21, 0);
    let (model, meta) = policy::checkpoint::load_model(&stem, &spec::obs_layout(), None, &Device::Cpu).expect("load");
    let default: Vec<f32> = spec.joints.iter().map(|j| j.default_angle_rad).collect();
    let mut last_action = vec![0.0f32; 12];
    let mut worst = 0.0f32;
    for _ in 0..300 {
        // The deploy loop's observation, from the robot's state and the spec alone.
        let w = env.world();
        let rot_inv = w.base_pose().rotation.inverse();
        let mut built = vec![f32::NAN; spec.observation.dim];
        for term in &spec.observation.terms {
            let values: Vec<f32> = match term.name.as_str() {
                "base_lin_vel" => (rot_inv * w.base_linvel_world()).to_array().to_vec(),
                "base_ang_vel" => (rot_inv * w.base_angvel_world()).to_array().to_vec(),
                "projected_gravity" => (rot_inv * Vector::new(0.0, 0.0, -1.0)).to_array().to_vec(),
                "command" => env.command().to_vec(),
                "joint_pos_rel" => w.joint_positions().iter().zip(&default).map(|(q, d)| q - d).collect(),
                "joint_vel" => w.joint_velocities().to_vec(),
                "last_action" => last_action
                    .iter()
                    .map(|a| a.clamp(-spec.action.clip, spec.action.clip))
                    .collect(),
                other => panic!("a term the deploy loop does not know: {other}"),
            };
            let [start, end] = term.range;
            assert_eq!(values.len(), end - start, "{}", term.name);
            built[start..end].copy_from_slice(&values);
        }
        worst = worst.max(max_abs_diff(&built, env.obs()));
        let mut x = env.obs().to_vec();
        meta.normalizer.normalize_slice(&mut x);
        let x = Tensor::from_vec(x, (1, 48), &Device::Cpu).expect("tensor");
        let a = to_vec(&model.forward(&x).expect("forward").mean);
        if env.step(&a).episode.is_some() {
            last_action = vec![0.0; 12];
        } else {
            last_action = a;
        }
    }
    println!("observation built from the spec: max |spec - env| = {worst:e} over 300 steps");
    assert!(worst <= 1e-5, "max abs error {worst}");
}
