//! An exported policy runs in a maintained ONNX runtime (tract, pure Rust) and gives the candle
//! model's action means; its deployment spec says what training used and reads back the same.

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
    let layers = layers(model);
    let cfg = layers.resolve_run().expect("config");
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
fn models_not_built_yet_and_unknown_formats_are_refused_with_clear_errors() {
    let dir = scratch("refused");
    let stem = checkpoint(&dir, "lstm");
    let err = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect_err("not built yet");
    assert!(format!("{err:#}").contains("only the MLP"), "{err:#}");
    let dir = scratch("format");
    let stem = checkpoint(&dir, "mlp");
    let sidecar = stem.with_extension("json");
    let mut meta: serde_json::Value = serde_json::from_slice(&std::fs::read(&sidecar).expect("sidecar")).expect("json");
    meta["format_version"] = 99.into();
    std::fs::write(&sidecar, meta.to_string()).expect("write");
    let err = export::export(&stem, &dir.join("config.toml"), &dir.join("out")).expect_err("unknown format");
    assert!(format!("{err:#}").contains("format version 99"), "{err:#}");
}
