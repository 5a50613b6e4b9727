//! `dynamite report`: aggregates suite results of several checkpoints — models × seeds — into
//! the study's tables: per sweep level, each model's mean over seeds with its 95 % t-interval;
//! per sweep, paired t-tests (matched by seed id; a missing seed is an error) of the first model
//! against each other model on the per-seed mean return over the sweep's levels, with
//! Holm–Bonferroni over that declared family (one family per sweep).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use evaluator::stats::{holm, paired_t, summarize};
use serde_json::json;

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

/// One parsed input.
#[derive(Debug, Clone)]
pub struct Input {
    /// Model name.
    pub model: String,
    /// Seed id.
    pub seed: u64,
    /// The suite result.
    pub suite: serde_json::Value,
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

/// (sweep, level index) -> (level label, mean return).
type LevelMeans = BTreeMap<(String, usize), (String, f64)>;

/// Mean return of every (sweep, level) of a suite.
fn level_means(suite: &serde_json::Value) -> LevelMeans {
    let mut out = BTreeMap::new();
    for sw in suite["sweeps"].as_array().into_iter().flatten() {
        let name = sw["name"].as_str().unwrap_or("?").to_string();
        for (i, l) in sw["levels"].as_array().into_iter().flatten().enumerate() {
            if let Some(m) = l["mean_return"].as_f64() {
                out.insert((name.clone(), i), (l["label"].as_str().unwrap_or("?").to_string(), m));
            }
        }
    }
    out
}

/// Builds the report from inputs.
pub fn aggregate(inputs: &[Input]) -> anyhow::Result<serde_json::Value> {
    let mut models: Vec<String> = Vec::new();
    for i in inputs {
        if !models.contains(&i.model) {
            models.push(i.model.clone());
        }
    }
    // model -> seed -> (sweep, level) -> (label, mean return)
    let mut table: BTreeMap<&str, BTreeMap<u64, LevelMeans>> = BTreeMap::new();
    for i in inputs {
        if table
            .entry(&i.model)
            .or_default()
            .insert(i.seed, level_means(&i.suite))
            .is_some()
        {
            anyhow::bail!("{} seed {} given twice", i.model, i.seed);
        }
    }
    let mut levels: BTreeMap<(String, usize), String> = BTreeMap::new();
    for seeds in table.values() {
        for per in seeds.values() {
            for (k, (label, _)) in per {
                levels.insert(k.clone(), label.clone());
            }
        }
    }
    let mut rows = Vec::new();
    for ((sweep, li), label) in &levels {
        let mut cells = serde_json::Map::new();
        for m in &models {
            let values: Vec<f64> = table[m.as_str()]
                .values()
                .filter_map(|per| per.get(&(sweep.clone(), *li)).map(|x| x.1))
                .collect();
            cells.insert(
                m.clone(),
                match summarize(&values, 0.95) {
                    Ok(s) => json!({ "n": s.n, "mean": s.mean, "sd": s.sd, "ci95": [s.ci_low, s.ci_high] }),
                    Err(_) => json!({ "n": values.len(), "mean": values.first() }),
                },
            );
        }
        rows.push(json!({ "sweep": sweep, "level": li, "label": label, "models": cells }));
    }
    let sweeps: Vec<String> = levels
        .keys()
        .map(|(s, _)| s.clone())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    let mut tests = Vec::new();
    for sweep in &sweeps {
        let per_seed_mean = |m: &str| -> Vec<(u64, f64)> {
            table[m]
                .iter()
                .map(|(seed, per)| {
                    let v: Vec<f64> = per.iter().filter(|(k, _)| &k.0 == sweep).map(|(_, x)| x.1).collect();
                    (*seed, v.iter().sum::<f64>() / v.len().max(1) as f64)
                })
                .collect()
        };
        let base = &models[0];
        let mut family = Vec::new();
        for other in models.iter().skip(1) {
            let t = paired_t((base, &per_seed_mean(base)), (other, &per_seed_mean(other)))
                .with_context(|| format!("sweep {sweep}: {base} vs {other}"))?;
            family.push((other.clone(), t));
        }
        let adjusted = holm(&family.iter().map(|(_, t)| t.p).collect::<Vec<_>>());
        for ((other, t), p_holm) in family.into_iter().zip(adjusted) {
            tests.push(json!({
                "sweep": sweep, "a": base, "b": other, "mean_diff": t.mean_diff, "t": t.t, "df": t.df,
                "p": t.p, "p_holm": p_holm, "cohens_dz": t.effect,
            }));
        }
    }
    Ok(json!({ "models": models, "rows": rows, "tests": tests }))
}

/// The report as Markdown.
pub fn markdown(report: &serde_json::Value) -> String {
    let mut s = String::new();
    let models: Vec<String> = report["models"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|m| m.as_str().map(String::from))
        .collect();
    let f = |v: &serde_json::Value| v.as_f64().map(|x| format!("{x:.2}")).unwrap_or_else(|| "-".into());
    let _ = writeln!(
        s,
        "# Report: mean return per sweep level (mean over seeds [95% t-interval])\n"
    );
    let _ = writeln!(s, "| sweep | level | {} |", models.join(" | "));
    let _ = writeln!(s, "| --- | --- |{}", " ---: |".repeat(models.len()));
    for r in report["rows"].as_array().into_iter().flatten() {
        let cells: Vec<String> = models
            .iter()
            .map(|m| {
                let c = &r["models"][m];
                format!(
                    "{} [{}, {}] (n={})",
                    f(&c["mean"]),
                    f(&c["ci95"][0]),
                    f(&c["ci95"][1]),
                    c["n"]
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} | {} | {} |",
            r["sweep"].as_str().unwrap_or("?"),
            r["label"].as_str().unwrap_or("?"),
            cells.join(" | ")
        );
    }
    let _ = writeln!(
        s,
        "\n## Paired t-tests by seed on the mean over levels (Holm over each sweep's family)\n"
    );
    let _ = writeln!(s, "| sweep | comparison | mean diff | t | df | p | p (Holm) | d_z |");
    let _ = writeln!(s, "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for t in report["tests"].as_array().into_iter().flatten() {
        let _ = writeln!(
            s,
            "| {} | {} vs {} | {} | {} | {} | {:.4} | {:.4} | {} |",
            t["sweep"].as_str().unwrap_or("?"),
            t["a"].as_str().unwrap_or("?"),
            t["b"].as_str().unwrap_or("?"),
            f(&t["mean_diff"]),
            f(&t["t"]),
            f(&t["df"]),
            t["p"].as_f64().unwrap_or(f64::NAN),
            t["p_holm"].as_f64().unwrap_or(f64::NAN),
            f(&t["cohens_dz"])
        );
    }
    s
}

/// Runs `dynamite report`.
pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    let mut inputs = Vec::new();
    for s in &args.inputs {
        let (model, seed, path) = parse_input(s)?;
        let suite: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?)
                .with_context(|| format!("parsing {}", path.display()))?;
        inputs.push(Input { model, seed, suite });
    }
    let report = aggregate(&inputs)?;
    std::fs::create_dir_all(&args.out)?;
    std::fs::write(args.out.join("report.json"), serde_json::to_vec_pretty(&report)?)?;
    let md = markdown(&report);
    std::fs::write(args.out.join("report.md"), &md)?;
    println!("{md}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn suite(returns: &[f64]) -> serde_json::Value {
        json!({ "sweeps": [{ "name": "friction", "levels": returns.iter().enumerate()
            .map(|(i, r)| json!({ "label": format!("L{i}"), "mean_return": r })).collect::<Vec<_>>() }] })
    }

    #[test]
    fn seeds_are_paired_by_id_and_a_missing_one_is_an_error() {
        let inputs = vec![
            Input {
                model: "dynamite".into(),
                seed: 1,
                suite: suite(&[10.0, 8.0]),
            },
            Input {
                model: "dynamite".into(),
                seed: 2,
                suite: suite(&[12.0, 9.0]),
            },
            Input {
                model: "dynamite".into(),
                seed: 3,
                suite: suite(&[11.0, 7.0]),
            },
            Input {
                model: "mlp".into(),
                seed: 3,
                suite: suite(&[10.0, 5.0]),
            },
            Input {
                model: "mlp".into(),
                seed: 1,
                suite: suite(&[9.0, 6.0]),
            },
            Input {
                model: "mlp".into(),
                seed: 2,
                suite: suite(&[10.0, 6.0]),
            },
        ];
        let r = aggregate(&inputs).expect("report");
        let t = &r["tests"][0];
        // Per-seed means over levels: dynamite 9, 10.5, 9; mlp 7.5, 8, 7.5 -> diffs 1.5, 2.5, 1.5.
        assert!((t["mean_diff"].as_f64().expect("diff") - 11.0 / 6.0).abs() < 1e-12);
        assert_eq!(r["rows"][0]["models"]["mlp"]["n"], 3);
        let err = aggregate(&inputs[..5]).expect_err("seed 2 of mlp missing");
        assert!(format!("{err:#}").contains("seed 2"), "{err:#}");
    }
}
