//! The `dynamite` binary end to end: bad configuration is refused with the field named, a short
//! training run writes its run directory, and `--resume` continues it from the last checkpoint.

use std::path::PathBuf;
use std::process::Command;

fn dynamite(dir: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dynamite"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("the binary runs")
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dynamite-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch dir");
    dir
}

#[test]
fn a_bad_override_is_refused_with_the_field_and_allowed_values() {
    let dir = scratch("badcfg");
    let out = dynamite(
        &dir,
        &[
            "sim",
            "rollout",
            "--steps",
            "1",
            "--set",
            "task.randomization.friction=[2.0, 1.0]",
        ],
    );
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("task.randomization.friction") && err.contains("lo <= hi"),
        "{err}"
    );
    let out = dynamite(&dir, &["train", "--set", "ppo.minibatchs=4"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("minibatches"));
}

#[test]
fn training_writes_metrics_and_checkpoints_and_resume_continues_the_run() {
    let dir = scratch("resume");
    let common = [
        "train",
        "--run",
        "t",
        "--set",
        "ppo.n_envs=16",
        "--set",
        "ppo.rollout_len=8",
        "--set",
        "train.checkpoint_every=1",
    ];
    let first = dynamite(&dir, &[&common[..], &["--set", "train.iterations=2"]].concat());
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let run = dir.join("runs/t");
    assert!(run.join("config.toml").exists() && run.join("ckpt/v000002.safetensors").exists());
    assert!(
        run.join("ckpt/v000002.train.safetensors").exists(),
        "training state is saved beside the weights"
    );

    // A flipped bit in any file of the checkpoint is refused, naming the file; the intact
    // checkpoint then resumes (below).
    let resume_3 = [&common[..], &["--set", "train.iterations=3", "--resume"]].concat();
    for file in ["v000002.safetensors", "v000002.train.safetensors", "v000002.envs"] {
        let path = run.join("ckpt").join(file);
        let good = std::fs::read(&path).expect("checkpoint file");
        let mut flipped = good.clone();
        let at = flipped.len() - 3;
        flipped[at] ^= 0x10;
        std::fs::write(&path, &flipped).expect("flip a bit");
        let out = dynamite(&dir, &resume_3);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{file} with a flipped bit was accepted");
        assert!(err.contains("CRC-32") && err.contains(file), "{file}: {err}");
        std::fs::write(&path, &good).expect("restore");
    }

    let changed = dynamite(
        &dir,
        &[
            &common[..],
            &["--set", "train.iterations=3", "--set", "ppo.clip=0.3", "--resume"],
        ]
        .concat(),
    );
    assert!(
        !changed.status.success(),
        "a resume with a different configuration is refused"
    );

    // As if the first run had gone on past its last checkpoint and been killed in iteration 4:
    // a metrics line for iteration 3 the resumed run will recompute.
    let metrics_path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&metrics_path).expect("metrics");
    let mut stale: serde_json::Value = serde_json::from_str(text.lines().last().expect("a line")).expect("json");
    stale["iteration"] = serde_json::json!(3);
    stale["stale"] = serde_json::json!(true);
    std::fs::write(&metrics_path, format!("{text}{stale}\n")).expect("append");

    let resumed = dynamite(
        &dir,
        &[&common[..], &["--set", "train.iterations=3", "--resume"]].concat(),
    );
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    let superseded = std::fs::read_to_string(run.join("metrics.superseded.jsonl")).expect("set-aside metrics");
    assert_eq!(superseded.lines().count(), 1, "the stale line is set aside, not lost");
    assert!(superseded.contains("\"stale\":true"));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .map(|l| serde_json::from_str(l).expect("json line"))
        .collect();
    let iterations: Vec<u64> = lines
        .iter()
        .map(|l| l["iteration"].as_u64().expect("iteration"))
        .collect();
    assert_eq!(iterations, [1, 2, 3]);
    assert_eq!(
        lines[2]["env_steps"].as_u64(),
        Some(3 * 16 * 8),
        "env steps continue across the resume"
    );

    let eval = dynamite(
        &dir,
        &[
            "eval",
            "--ckpt",
            "runs/t/ckpt/v000003",
            "--episodes",
            "2",
            "--envs",
            "2",
        ],
    );
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&eval.stdout).expect("eval prints json");
    assert_eq!(summary["episodes"].as_u64(), Some(2));
    let wrong_task = dynamite(
        &dir,
        &[
            "eval",
            "--ckpt",
            "runs/t/ckpt/v000003",
            "--task",
            "push",
            "--episodes",
            "1",
        ],
    );
    assert!(!wrong_task.status.success(), "a checkpoint of another task is refused");
}

/// The metrics of a line that do not depend on timing.
fn untimed(line: &serde_json::Value) -> serde_json::Value {
    serde_json::json!({
        "iteration": line["iteration"], "env_steps": line["env_steps"], "episode": line["episode"],
        "loss": line["loss"], "gradient_flow": line["gradient_flow"], "action_std": line["action_std"],
        "randomization_scale": line["randomization_scale"], "late_pushes": line["late_pushes"],
    })
}

#[test]
fn stopping_and_resuming_gives_bitwise_the_same_next_iteration_as_an_uninterrupted_run() {
    // The MLP also runs the randomization curriculum, gated so that it widens after every
    // iteration in which an episode ends: its scale must survive the resume too. And its pushes
    // come every 0.1 s, 2 m/s instead of 0.5 from its third iteration on (the late regime from
    // two iterations' env steps): the resume lands on the switch.
    let late_pushes = [
        "--set",
        "task.pushes.late.from_env_steps=256",
        "--set",
        "task.pushes.late.magnitude=[2.0, 2.0]",
        "--set",
        "task.pushes.late.interval_s=[0.1, 0.1]",
    ];
    let curriculum = [
        "--set",
        "task.pushes.interval_s=[0.1, 0.1]",
        "--set",
        "task.pushes.magnitude=[0.5, 0.5]",
        "--set",
        "task.randomization_curriculum.enabled=true",
        "--set",
        "task.randomization_curriculum.step=0.3",
        "--set",
        "task.randomization_curriculum.min_length_fraction=0",
        "--set",
        "task.randomization_curriculum.max_tracking_error=100",
    ];
    for model in ["mlp", "lstm", "dynamite"] {
        let dir = scratch(&format!("exact-{model}"));
        let with_curriculum: &[&str] = if model == "mlp" { &curriculum } else { &[] };
        let with_late: &[&str] = if model == "mlp" { &late_pushes } else { &[] };
        let common = [
            &[
                "train",
                "--task",
                "randomized",
                "--model",
                model,
                "--set",
                "ppo.n_envs=8",
                "--set",
                "ppo.rollout_len=16",
                "--set",
                "ppo.minibatches=2",
                "--set",
                "ppo.epochs=2",
                "--set",
                "train.checkpoint_every=1",
            ][..],
            with_curriculum,
        ]
        .concat();
        let run = |name: &str, extra: &[&str]| {
            let args = [&common[..], with_late, &["--run", name], extra].concat();
            let out = dynamite(&dir, &args);
            assert!(
                out.status.success(),
                "{model}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        run("whole", &["--set", "train.iterations=3"]);
        run("parts", &["--set", "train.iterations=2"]);
        run("parts", &["--set", "train.iterations=3", "--resume"]);
        let lines = |name: &str| -> Vec<serde_json::Value> {
            std::fs::read_to_string(dir.join("runs").join(name).join("metrics.jsonl"))
                .expect("metrics")
                .lines()
                .map(|l| untimed(&serde_json::from_str(l).expect("json line")))
                .collect()
        };
        let (whole, parts) = (lines("whole"), lines("parts"));
        assert_eq!(whole.len(), 3);
        assert_eq!(whole, parts, "{model}: the resumed run's metrics differ");
        let scales: Vec<f64> = whole
            .iter()
            .map(|l| l["randomization_scale"].as_f64().expect("the scale is logged"))
            .collect();
        if model == "mlp" {
            assert_eq!(scales[0], 0.0, "the curriculum starts at the nominal point");
            assert!(scales[2] > scales[0], "and widens: {scales:?}");
            let late: Vec<&serde_json::Value> = whole.iter().map(|l| &l["late_pushes"]).collect();
            assert_eq!(late, [false, false, true], "the late pushes from 256 env steps on");
            // Without the late section the third iteration is another one: the regime acts.
            let args = [&common[..], &["--run", "plain", "--set", "train.iterations=3"]].concat();
            let out = dynamite(&dir, &args);
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let plain = lines("plain");
            let episodes = |l: &[serde_json::Value]| l.iter().map(|x| x["episode"].clone()).collect::<Vec<_>>();
            assert_eq!(
                episodes(&plain[..2]),
                episodes(&whole[..2]),
                "the same run before the switch"
            );
            assert_ne!(plain[2]["loss"], whole[2]["loss"], "harder pushes from the third");
        } else {
            assert_eq!(scales, [1.0; 3], "without the curriculum, the full ranges");
        }
        let weights =
            |name: &str| std::fs::read(dir.join("runs").join(name).join("ckpt/v000003.safetensors")).expect("weights");
        assert!(
            weights("whole") == weights("parts"),
            "{model}: the resumed run's weights differ"
        );
        let ckpt = dir.join("runs/parts/ckpt");
        assert!(
            ckpt.join("v000003.envs").exists(),
            "the envs' state is saved beside the checkpoint"
        );
        assert!(!ckpt.join("v000002.envs").exists(), "only the newest env state is kept");
    }
}

/// `eval --ckpt` reads the presets from the checkpoint: the committed MLP trained on
/// `randomized` evaluates with no other flag (the flag defaults, `flat`, would be refused as
/// another task), and a `--model` of another kind than the checkpoint's is an error naming both.
#[test]
fn eval_takes_the_checkpoints_presets_and_refuses_a_contradicting_model() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let ckpt = root.join("docs/checkpoints/gate-mlp-entfork/ckpt/v003000");
    let ckpt = ckpt.to_str().expect("utf-8 path");
    let dir = scratch("eval-presets");
    let eval = dynamite(
        &dir,
        &[
            "eval",
            "--ckpt",
            ckpt,
            "--episodes",
            "1",
            "--envs",
            "1",
            "--threads",
            "1",
        ],
    );
    assert!(eval.status.success(), "{}", String::from_utf8_lossy(&eval.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&eval.stdout).expect("eval prints json");
    assert_eq!(summary["episodes"].as_u64(), Some(1));
    let wrong = dynamite(&dir, &["eval", "--ckpt", ckpt, "--model", "lstm", "--episodes", "1"]);
    assert!(!wrong.status.success(), "another model kind is refused");
    let err = String::from_utf8_lossy(&wrong.stderr);
    assert!(
        err.contains("--model lstm is a lstm model") && err.contains("holds a mlp model"),
        "{err}"
    );
}

/// `study --models` plans only those arms of the grid, and an arm the preset lacks is refused
/// naming the ones it has.
#[test]
fn a_study_restricted_to_some_models_plans_only_them() {
    let dir = scratch("study-models");
    let out = dynamite(
        &dir,
        &["study", "--preset", "pilot", "--models", "mlp,lstm", "--dry-run"],
    );
    let plan = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{plan}");
    assert!(plan.contains("6 runs") && !plan.contains("dynamite: seeds"), "{plan}");
    let out = dynamite(
        &dir,
        &["study", "--preset", "pilot", "--models", "transformer", "--dry-run"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("allowed mlp, lstm, dynamite"),
        "{err}"
    );
    assert!(!dir.join("runs").exists(), "a dry run writes nothing");
}
