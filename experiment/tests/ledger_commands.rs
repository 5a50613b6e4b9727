//! The commands `docs/runs/LEDGER.md` gives for the runs in flight still resume them: each
//! resolves, on this build, to the configuration its committed `config.toml` holds (budgets and
//! checkpoint cadence aside, as `--resume` checks). A change to a preset or to what a
//! configuration writes breaks them; this test says so before a resume does.

use std::path::{Path, PathBuf};

/// Splits a command line at spaces, keeping single-quoted words whole (the ledger's quoting).
fn words(command: &str) -> Vec<String> {
    let (mut out, mut word, mut quoted) = (Vec::new(), String::new(), false);
    for c in command.chars() {
        match c {
            '\'' => quoted = !quoted,
            ' ' if !quoted => {
                if !word.is_empty() {
                    out.push(std::mem::take(&mut word));
                }
            }
            _ => word.push(c),
        }
    }
    if !word.is_empty() {
        out.push(word);
    }
    out
}

/// The repository root (the ledger's paths are relative to it).
fn repository() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The run name and the configuration layers of a `dynamite train` command (for the flags it
/// leaves out, the CLI's defaults: `src/config.rs`, `ConfigArgs`).
fn layers(command: &str) -> (String, spec::Layers) {
    let words = words(command);
    assert_eq!(words[..2], ["dynamite", "train"], "{command}");
    let mut layers = spec::Layers {
        task: "flat".into(),
        gains: "train".into(),
        rewards: "isaaclab".into(),
        model: "mlp".into(),
        config: None,
        overrides: Vec::new(),
    };
    let mut run = String::new();
    let mut it = words[2..].iter();
    while let Some(flag) = it.next() {
        let mut value = || {
            it.next()
                .unwrap_or_else(|| panic!("{flag} without a value: {command}"))
                .clone()
        };
        match flag.as_str() {
            "--run" => run = value(),
            "--task" => layers.task = value(),
            "--model" => layers.model = value(),
            "--gains" => layers.gains = value(),
            "--rewards" => layers.rewards = value(),
            "--config" => layers.config = Some(repository().join(value())),
            "--set" => layers.overrides.push(value()),
            "--resume" => {}
            other => panic!("unknown flag {other} in {command}"),
        }
    }
    (run, layers)
}

/// The `dynamite train` command of each row of the ledger's "In flight" table.
fn in_flight_commands(ledger: &str) -> Vec<String> {
    let table = ledger
        .split("## In flight")
        .nth(1)
        .and_then(|rest| rest.split("\n## ").next())
        .expect("an In flight section");
    table
        .lines()
        .filter(|line| line.starts_with("| `"))
        .filter_map(|row| {
            let start = row.find("`dynamite train ")? + 1;
            let end = start + row[start..].find('`')?;
            Some(row[start..end].to_string())
        })
        .collect()
}

#[test]
fn the_ledgers_commands_resume_the_runs_in_flight() {
    let root = repository();
    let ledger = std::fs::read_to_string(root.join("docs/runs/LEDGER.md")).expect("the ledger");
    let commands = in_flight_commands(&ledger);
    let mut broken = Vec::new();
    for command in &commands {
        let (run, layers) = layers(command);
        let dir = root.join("docs/checkpoints").join(&run);
        let outcome = layers.resolve_run().and_then(|cfg| {
            cfg.check_resume(&dir)?;
            // The newest committed checkpoint's model is the one the command builds.
            let stem = learner::latest_checkpoint(&dir.join("ckpt"))?
                .ok_or_else(|| anyhow::anyhow!("no checkpoint with train state committed"))?;
            let sidecar = std::fs::read(stem.with_extension("json"))?;
            let meta = policy::checkpoint::ModelMeta::from_json(&sidecar).map_err(anyhow::Error::msg)?;
            anyhow::ensure!(
                meta.policy == cfg.model,
                "{}: its model configuration differs from the command's",
                stem.display()
            );
            Ok(())
        });
        if let Err(e) = outcome {
            broken.push(format!("{run}: {e:#}"));
        }
    }
    assert!(commands.len() >= 5, "{} runs in flight", commands.len());
    assert!(
        broken.is_empty(),
        "ledger commands that do not resume their run:\n{}",
        broken.join("\n")
    );
}

#[test]
fn a_quoted_list_stays_one_word() {
    assert_eq!(
        words("dynamite train --set 'model.head_layers=[256, 256, 128]' --resume"),
        [
            "dynamite",
            "train",
            "--set",
            "model.head_layers=[256, 256, 128]",
            "--resume"
        ]
    );
}
