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

/// The run name and the configuration layers of a `dynamite train` command (the CLI's defaults
/// for the flags it leaves out).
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
            "--config" => layers.config = Some(PathBuf::from(value())),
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
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let ledger = std::fs::read_to_string(root.join("docs/runs/LEDGER.md")).expect("the ledger");
    let (mut checked, mut broken) = (0, Vec::new());
    for command in in_flight_commands(&ledger) {
        let (run, layers) = layers(&command);
        let dir = root.join("docs/checkpoints").join(&run);
        if !dir.join("config.toml").exists() {
            continue;
        }
        let outcome = layers.resolve_run().and_then(|cfg| cfg.check_resume(&dir));
        if let Err(e) = outcome {
            broken.push(format!("{run}: {e:#}"));
        }
        checked += 1;
    }
    assert!(checked >= 5, "{checked} runs in flight with a committed config");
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
