//! The env states committed with the runs in flight decode with this build and restore into a
//! collector of their run's configuration, so that `docs/runs/LEDGER.md`'s `--resume` commands
//! continue them exactly. (A change to what an env serializes breaks them; this test says so
//! before a resume does.)

use std::path::PathBuf;

#[test]
fn every_committed_env_state_restores() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let (mut checked, mut broken) = (0, Vec::new());
    for entry in std::fs::read_dir(root.join("docs/checkpoints")).expect("docs/checkpoints") {
        let run = entry.expect("entry").path();
        let Ok(files) = std::fs::read_dir(run.join("ckpt")) else {
            continue;
        };
        for file in files.map(|f| f.expect("file").path()) {
            if file.extension().is_none_or(|e| e != "envs") {
                continue;
            }
            let text = std::fs::read_to_string(run.join("config.toml")).expect("the run's config.toml");
            let cfg = spec::RunConfig::from_toml(&text).expect("the run's config parses");
            let mut collector = actor::Collector::new(
                cfg.sim.clone(),
                &cfg.model,
                cfg.ppo.n_envs,
                cfg.ppo.rollout_len,
                cfg.train.seed,
                0,
                1,
            )
            .expect("collector");
            let bytes = std::fs::read(&file).expect("env state");
            if let Err(e) = collector.restore_state(&bytes) {
                broken.push(format!("{}: {e:#}", file.display()));
            }
            checked += 1;
        }
    }
    assert!(checked >= 3, "{checked} committed env states found");
    assert!(
        broken.is_empty(),
        "env states that do not restore:\n{}",
        broken.join("\n")
    );
}
