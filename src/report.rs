//! `dynamite report MODEL:SEED=PATH …`: reads suite results and writes the aggregated tables
//! and tests (`evaluator::report`) as `report.json` and `report.md`.

use std::path::PathBuf;

use anyhow::Context;
use evaluator::report::{Input, aggregate, markdown};

/// Arguments of `dynamite report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// Inputs as `MODEL:SEED=PATH` (PATH: a `suite.json` written by `eval --suite`); the first
    /// model named is the one compared against the others.
    #[arg(required = true)]
    inputs: Vec<String>,
    /// Output directory for report.json and report.md.
    #[arg(long, default_value = "report")]
    out: PathBuf,
}

fn parse_input(s: &str) -> anyhow::Result<(String, u64, PathBuf)> {
    let (label, path) = s
        .split_once('=')
        .with_context(|| format!("`{s}`: expected MODEL:SEED=PATH"))?;
    let (model, seed) = label
        .split_once(':')
        .with_context(|| format!("`{s}`: expected MODEL:SEED=PATH"))?;
    let seed: u64 = seed
        .parse()
        .with_context(|| format!("`{s}`: the seed must be an integer"))?;
    Ok((model.to_string(), seed, PathBuf::from(path)))
}

/// Runs `dynamite report`.
pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    let mut inputs = Vec::new();
    for s in &args.inputs {
        let (model, seed, path) = parse_input(s)?;
        let suite: evaluator::suite::SuiteReport =
            serde_json::from_slice(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?)
                .with_context(|| format!("parsing {}", path.display()))?;
        inputs.push(Input { model, seed, suite });
    }
    let report = aggregate(&inputs)?;
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("report.json"), spec::json::pretty(&report))?;
    let md = markdown(&report);
    std::fs::write(args.out.join("report.md"), &md)?;
    println!("{md}");
    Ok(())
}
