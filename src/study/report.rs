//! The study report: per-model summaries of the grid's evaluations (in-distribution, sweeps
//! with seed-paired tests, the 2x2 factorial, push recovery, representation), the Markdown
//! tables, `study.json` and the figures, rewritten from whatever has been evaluated so far.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::json;

use super::{Cell, Preset};
use evaluator::report::Input;

fn read_json(path: &Path) -> anyhow::Result<serde_json::Value> {
    serde_json::from_slice(&std::fs::read(path).with_context(|| format!("reading {}", path.display()))?)
        .with_context(|| format!("parsing {}", path.display()))
}

/// The evaluations of one trained cell (each skipped when its result exists).
/// Each run of `task` in grid order with its parsed `runs/<run>/eval/<file>`; runs without the
/// file (not evaluated yet) are left out.
fn evaluations(p: &Preset, task: &str, file: &str) -> Vec<(Cell, serde_json::Value)> {
    p.cells()
        .into_iter()
        .filter(|c| c.task == task)
        .filter_map(|c| {
            let path = PathBuf::from("runs").join(c.run_name(p.name)).join("eval").join(file);
            read_json(&path).ok().map(|v| (c, v))
        })
        .collect()
}

/// The values of `evaluations` grouped by model name.
fn by_model(runs: Vec<(Cell, serde_json::Value)>) -> BTreeMap<String, Vec<serde_json::Value>> {
    let mut out: BTreeMap<String, Vec<serde_json::Value>> = BTreeMap::new();
    for (cell, v) in runs {
        out.entry(cell.model.to_string()).or_default().push(v);
    }
    out
}

pub use evaluator::suite::figures::Curves;

fn learning_curves(p: &Preset, task: &str) -> Curves {
    let mut curves = Curves::new();
    for cell in p.cells().iter().filter(|c| c.task == task) {
        let path = PathBuf::from("runs").join(cell.run_name(p.name)).join("metrics.jsonl");
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let pts: Vec<(f64, f64)> = text
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter_map(|l| Some((l["env_steps"].as_f64()?, l["episode"]["return"].as_f64()?)))
            .collect();
        curves.entry(cell.model.to_string()).or_default().push(pts);
    }
    curves
}

/// Bootstrap resamples of a per-seed mean, and the seed of their draws (fixed: the report is a
/// function of the runs).
const BOOTSTRAP_RESAMPLES: usize = 10_000;
const BOOTSTRAP_SEED: u64 = 0;

/// Mean of a per-seed value over seeds with its 95 % t-interval and its 95 % percentile
/// bootstrap interval (both `null` below two seeds). With few seeds the bootstrap interval is
/// narrower than the t-interval: it cannot see beyond the observed seeds, which is why both are
/// reported.
fn mean_ci(x: &[f64]) -> serde_json::Value {
    let boot = evaluator::stats::bootstrap_mean_ci(x, 0.95, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
        .ok()
        .map(|(lo, hi)| [lo, hi]);
    match evaluator::stats::summarize(x, 0.95) {
        Ok(s) => json!({ "mean": s.mean, "ci95": [s.ci_low, s.ci_high], "bootstrap95": boot, "n": x.len() }),
        Err(_) => json!({ "mean": x.first(), "ci95": null, "bootstrap95": null, "n": x.len() }),
    }
}

/// Whether an `id.json` says the policy walks under randomization.
fn walks_randomized(id: &serde_json::Value) -> bool {
    id["under_randomization"]["walks_under_randomization"].as_bool() == Some(true)
}

/// (model, in-distribution return, severe-OOD return) of one seed.
pub type ParetoPoint = (String, f64, f64);

/// The per-model summary of the in-distribution evaluations.
fn id_summary(p: &Preset, task: &str) -> serde_json::Value {
    let by_model = by_model(evaluations(p, task, "id.json"));
    let mut table = serde_json::Map::new();
    for (model, ids) in &by_model {
        let col = |k: &str| ids.iter().filter_map(|v| v[k].as_f64()).collect::<Vec<_>>();
        table.insert(
            model.clone(),
            json!({
                "mean_return": mean_ci(&col("mean_return")), "timeout_fraction": mean_ci(&col("timeout_fraction")),
                "tracking_error_xy": mean_ci(&col("tracking_error_xy")), "mean_length": mean_ci(&col("mean_length")),
                "walking": ids.iter().filter(|v| v["walking"].as_bool() == Some(true)).count(),
                // Evaluations from before the randomized criterion existed do not carry it.
                "walking_under_randomization": ids
                    .iter()
                    .all(|v| v["under_randomization"].is_object())
                    .then(|| ids.iter().filter(|v| walks_randomized(v)).count()),
                "walking_both": ids
                    .iter()
                    .all(|v| v["under_randomization"].is_object())
                    .then(|| ids.iter().filter(|v| v["walking"].as_bool() == Some(true) && walks_randomized(v)).count()),
            }),
        );
    }
    serde_json::Value::Object(table)
}

/// (model, seed, in-distribution return, severe-OOD return averaged over sweeps) of one run.
type SeedReturns = (String, u64, f64, Option<f64>);

/// Per run with results, its `SeedReturns`.
fn per_seed_returns(p: &Preset, task: &str) -> Vec<SeedReturns> {
    let severe: Vec<(Cell, f64)> = evaluations(p, task, "all/suite.json")
        .into_iter()
        .filter_map(|(cell, all)| {
            let v: Vec<f64> = all["sweeps"]
                .as_array()?
                .iter()
                .filter_map(|s| s["derived"]["severe_mean"].as_f64())
                .collect();
            (!v.is_empty()).then(|| (cell, v.iter().sum::<f64>() / v.len() as f64))
        })
        .collect();
    evaluations(p, task, "id.json")
        .into_iter()
        .filter_map(|(cell, id)| {
            let severe = severe.iter().find(|(c, _)| *c == cell).map(|(_, v)| *v);
            Some((cell.model.to_string(), cell.seed, id["mean_return"].as_f64()?, severe))
        })
        .collect()
}

/// The study's 2x2 factorial (DynaMITE = bottleneck + aux, `no_aux` = bottleneck, `aux_only` =
/// aux, `no_latent` = neither), paired by seed, on the in-distribution and the severe-OOD return
/// of `rows` (from `per_seed_returns`); `None` unless the grid has all four arms.
fn factorial(p: &Preset, rows: &[SeedReturns]) -> Option<serde_json::Value> {
    const ARMS: [&str; 4] = ["dynamite", "no_aux", "aux_only", "no_latent"];
    if !ARMS.iter().all(|a| p.groups.iter().any(|(m, _)| m == a)) {
        return None;
    }
    let arm = |name: &str, severe: bool| -> Vec<(u64, f64)> {
        rows.iter()
            .filter(|r| r.0 == name)
            .filter_map(|r| Some((r.1, if severe { r.3? } else { r.2 })))
            .collect()
    };
    let test =
        |t: &evaluator::stats::TTest| json!({ "effect": t.mean_diff, "t": t.t, "df": t.df, "p": t.p, "d_z": t.effect });
    let mut out = serde_json::Map::new();
    for (name, severe) in [("in_distribution_return", false), ("severe_ood_return", true)] {
        let [a, b, c, d] = ARMS.map(|m| arm(m, severe));
        out.insert(
            name.into(),
            match evaluator::stats::factorial_2x2(&a, &b, &c, &d) {
                Ok(f) => json!({ "bottleneck": test(&f.bottleneck), "aux": test(&f.aux), "interaction": test(&f.interaction) }),
                Err(e) => json!({ "unavailable": e.to_string() }),
            },
        );
    }
    Some(serde_json::Value::Object(out))
}

fn factorial_markdown(f: &serde_json::Value) -> String {
    let mut s = String::from(
        "## 2x2 factorial (bottleneck x aux loss, paired by seed)\n\n| outcome | effect | estimate | t | p | d_z |\n| --- | --- | ---: | ---: | ---: | ---: |\n",
    );
    for (outcome, v) in f.as_object().into_iter().flatten() {
        if let Some(why) = v["unavailable"].as_str() {
            let _ = writeln!(s, "| {outcome} | unavailable: {why} | | | | |");
            continue;
        }
        for effect in ["bottleneck", "aux", "interaction"] {
            let e = &v[effect];
            let _ = writeln!(
                s,
                "| {outcome} | {effect} | {} | {} | {} | {} |",
                fmt_num(&e["effect"]),
                fmt_num(&e["t"]),
                fmt_num(&e["p"]),
                fmt_num(&e["d_z"])
            );
        }
    }
    s
}

/// Per model, per push magnitude: the push-recovery outcomes of its seeds' `all` suites, each a
/// `mean_ci` over seeds.
fn push_summary(p: &Preset, task: &str) -> serde_json::Value {
    let runs = evaluations(p, task, "all/suite.json")
        .into_iter()
        .filter_map(|(cell, s)| Some((cell, s["push_recovery"].get("magnitudes")?.clone())))
        .collect();
    let by_model = by_model(runs);
    let mut out = serde_json::Map::new();
    for (model, seeds) in by_model {
        let mut magnitudes: Vec<f64> = seeds
            .iter()
            .flat_map(|rows| {
                rows.as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|r| r["magnitude"].as_f64())
            })
            .collect();
        magnitudes.sort_by(f64::total_cmp);
        magnitudes.dedup();
        let rows: Vec<serde_json::Value> = magnitudes
            .iter()
            .map(|&m| {
                let at = |key: &str| -> Vec<f64> {
                    seeds
                        .iter()
                        .filter_map(|rows| {
                            let row = rows.as_array()?.iter().find(|r| r["magnitude"].as_f64() == Some(m))?;
                            row[key].as_f64()
                        })
                        .collect()
                };
                let total = |key: &str| at(key).iter().sum::<f64>() as u64;
                json!({
                    "magnitude": m, "pushed": total("pushed"), "episodes": total("episodes"),
                    "recovery_rate": mean_ci(&at("recovery_rate")), "fall_rate": mean_ci(&at("fall_rate")),
                    "mean_recovery_s": mean_ci(&at("mean_recovery_s")), "mean_peak_error": mean_ci(&at("mean_peak_error")),
                })
            })
            .collect();
        out.insert(model, serde_json::Value::Array(rows));
    }
    serde_json::Value::Object(out)
}

/// Whether any model had an episode standing at its push (so a recovery rate exists).
fn any_pushed(push: &serde_json::Value) -> bool {
    push.as_object()
        .into_iter()
        .flatten()
        .flat_map(|(_, rows)| rows.as_array().into_iter().flatten())
        .any(|r| r["pushed"].as_u64().is_some_and(|n| n > 0))
}

/// The push-recovery table: one row per (model, magnitude).
fn push_markdown(push: &serde_json::Value) -> String {
    let mut s = String::from(
        "## Push recovery (means over seeds [95 % t-interval]; a fall is a failure, never a recovery)\n\n\
         Rates are over the episodes still standing at the push (`pushed`, summed over seeds); an \
         episode that fell before it is not pushed, and with none pushed there is no rate (`-`).\n\n\
         | model | push (m/s) | pushed / episodes | recovery rate | fall rate | recovery time of the recovered (s) | peak error (m/s) |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for (model, rows) in push.as_object().into_iter().flatten() {
        for r in rows.as_array().into_iter().flatten() {
            let _ = writeln!(
                s,
                "| {model} | {} | {} / {} | {} | {} | {} | {} |",
                fmt_num(&r["magnitude"]),
                r["pushed"],
                r["episodes"],
                fmt_ci(&r["recovery_rate"]),
                fmt_ci(&r["fall_rate"]),
                fmt_ci(&r["mean_recovery_s"]),
                fmt_ci(&r["mean_peak_error"])
            );
        }
    }
    s
}

/// Per model, the representation metrics averaged over seeds.
fn representation_summary(p: &Preset, task: &str) -> serde_json::Value {
    let runs = evaluations(p, task, "representation/suite.json")
        .into_iter()
        .filter(|(_, s)| s["representation"].get("targets").is_some())
        .map(|(cell, s)| (cell, s["representation"].clone()))
        .collect();
    let by_model = by_model(runs);
    let mut out = serde_json::Map::new();
    for (model, reps) in by_model {
        let col = |f: &dyn Fn(&serde_json::Value) -> Option<f64>| reps.iter().filter_map(f).collect::<Vec<_>>();
        let (mut targets, mut mlp_targets) = (serde_json::Map::new(), serde_json::Map::new());
        let names: Vec<String> = reps[0]["targets"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|t| t["target"].as_str().map(String::from))
            .collect();
        for (k, name) in names.iter().enumerate() {
            targets.insert(name.clone(), mean_ci(&col(&|r| r["targets"][k]["ridge_r2"].as_f64())));
            mlp_targets.insert(name.clone(), mean_ci(&col(&|r| r["targets"][k]["mlp_r2"].as_f64())));
        }
        out.insert(
            model,
            json!({
                "ridge_r2": targets, "mlp_r2": mlp_targets,
                "mig": mean_ci(&col(&|r| r["disentanglement"]["mig"].as_f64())),
                "dci_disentanglement": mean_ci(&col(&|r| r["disentanglement"]["dci_disentanglement"].as_f64())),
                "sap": mean_ci(&col(&|r| r["disentanglement"]["sap"].as_f64())),
                "effective_rank": mean_ci(&col(&|r| r["geometry"]["effective_rank"].as_f64())),
            }),
        );
    }
    serde_json::Value::Object(out)
}

fn fmt_num(x: &serde_json::Value) -> String {
    evaluator::suite::fmt_fixed(x, 3)
}

/// `mean [t-interval]` of a `mean_ci` value.
fn fmt_ci(v: &serde_json::Value) -> String {
    match v["ci95"].as_array() {
        Some(ci) => format!("{} [{}, {}]", fmt_num(&v["mean"]), fmt_num(&ci[0]), fmt_num(&ci[1])),
        None => fmt_num(&v["mean"]),
    }
}

/// The bootstrap interval of a `mean_ci` value, `[lo, hi]`.
fn fmt_bootstrap(v: &serde_json::Value) -> String {
    match v["bootstrap95"].as_array() {
        Some(ci) => format!("[{}, {}]", fmt_num(&ci[0]), fmt_num(&ci[1])),
        None => "-".into(),
    }
}

/// The study's Markdown: in-distribution table, representation table, then the sweep report.
fn study_markdown(task: &str, id: &serde_json::Value, rep: &serde_json::Value, sweeps: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Study report: task `{task}`\n\nMeans over seeds [95 % t-interval]; the return also \
         with its 95 % percentile bootstrap interval over seeds ({BOOTSTRAP_RESAMPLES} resamples). \
         Figures: `learning_curves`, `pareto`, `sweeps`, `push_recovery` (PNG and SVG).\n"
    );
    let _ = writeln!(
        s,
        "## Walking: the in-distribution criterion (nominal dynamics) and walking under randomization\n"
    );
    let _ = writeln!(
        s,
        "| model | mean return | return, bootstrap | time-out fraction | tracking error (m/s) | walking seeds | walking under randomization | both |"
    );
    let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let count = |v: &serde_json::Value| v.as_u64().map(|n| n.to_string()).unwrap_or_else(|| "-".into());
    for (model, v) in id.as_object().into_iter().flatten() {
        let _ = writeln!(
            s,
            "| {model} | {} | {} | {} | {} | {} | {} | {} |",
            fmt_ci(&v["mean_return"]),
            fmt_bootstrap(&v["mean_return"]),
            fmt_ci(&v["timeout_fraction"]),
            fmt_ci(&v["tracking_error_xy"]),
            v["walking"],
            count(&v["walking_under_randomization"]),
            count(&v["walking_both"])
        );
    }
    if rep.as_object().is_some_and(|o| !o.is_empty()) {
        let _ = writeln!(
            s,
            "\n## Representation (ridge probe R² grouped by episode; disentanglement)\n"
        );
        let _ = writeln!(
            s,
            "| model | ridge R² per target | MLP-probe R² per target | MIG | DCI-D | SAP | effective rank |"
        );
        let _ = writeln!(s, "| --- | --- | --- | ---: | ---: | ---: | ---: |");
        for (model, v) in rep.as_object().into_iter().flatten() {
            let per_target = |key: &str| -> String {
                v[key]
                    .as_object()
                    .into_iter()
                    .flatten()
                    .map(|(k, x)| match x["mean"].as_f64() {
                        Some(m) => format!("{k} {m:.2}"),
                        None => format!("{k} -"),
                    })
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let _ = writeln!(
                s,
                "| {model} | {} | {} | {} | {} | {} | {} |",
                per_target("ridge_r2"),
                per_target("mlp_r2"),
                fmt_ci(&v["mig"]),
                fmt_ci(&v["dci_disentanglement"]),
                fmt_ci(&v["sap"]),
                fmt_ci(&v["effective_rank"])
            );
        }
    }
    let _ = writeln!(s, "\n{sweeps}");
    s
}

/// Writes the report of every task from what has been evaluated so far.
pub fn write_report(p: &Preset) -> anyhow::Result<PathBuf> {
    let root = PathBuf::from("runs").join(format!("study-{}", p.name)).join("report");
    for &task in &p.tasks {
        let out = root.join(task);
        std::fs::create_dir_all(&out)?;
        let mut inputs: Vec<Input> = evaluations(p, task, "all/suite.json")
            .into_iter()
            .map(|(cell, suite)| Input {
                model: cell.model.to_string(),
                seed: cell.seed,
                suite,
            })
            .collect();
        // The report compares its first model with each other one: DynaMITE against the baselines.
        inputs.sort_by_key(|i| i.model != "dynamite");
        let id = id_summary(p, task);
        let returns = per_seed_returns(p, task);
        let pareto: Vec<ParetoPoint> = returns
            .iter()
            .filter_map(|(m, _, id_return, severe)| Some((m.clone(), *id_return, (*severe)?)))
            .collect();
        let rep = representation_summary(p, task);
        // Paired tests need every model at each seed: a partial study reports the seeds every
        // model has finished (never a re-pairing of what happens to exist).
        let total = p.cells().iter().filter(|c| c.task == task).count();
        let evaluated = inputs.len();
        let n_models = p.groups.len();
        let seeds_done: Vec<u64> = {
            let mut seeds: Vec<u64> = inputs.iter().map(|i| i.seed).collect();
            seeds.sort_unstable();
            seeds.dedup();
            seeds
                .into_iter()
                .filter(|s| inputs.iter().filter(|i| i.seed == *s).count() == n_models)
                .collect()
        };
        inputs.retain(|i| seeds_done.contains(&i.seed));
        let sweeps = if seeds_done.len() >= 2 {
            Some(evaluator::report::aggregate(&inputs)?)
        } else {
            None
        };
        let progress = format!("{evaluated} of {total} runs evaluated; seeds with every model: {seeds_done:?}");
        let sweeps_md = match &sweeps {
            Some(r) => format!("{progress}\n\n{}", evaluator::report::markdown(r)),
            None => format!("{progress}. Sweep tables and paired tests need two such seeds."),
        };
        let fact = factorial(p, &returns);
        let sweeps_md = match &fact {
            Some(f) => format!("{sweeps_md}\n{}", factorial_markdown(f)),
            None => sweeps_md,
        };
        let push = push_summary(p, task);
        let sweeps_md = if push.as_object().is_some_and(|o| !o.is_empty()) {
            let stem = out.join("push_recovery");
            let figure = if any_pushed(&push) {
                evaluator::suite::figures::push_curves(&push, &stem)?;
                String::new()
            } else {
                // An empty figure would read as "recovered 0 %": no file at all, and a line.
                for ext in ["png", "svg"] {
                    let _ = std::fs::remove_file(stem.with_extension(ext));
                }
                "\nNo episode of any model stood until its push, so there is no push-recovery figure.\n".into()
            };
            format!("{sweeps_md}\n{}{figure}", push_markdown(&push))
        } else {
            sweeps_md
        };
        let curves = learning_curves(p, task);
        evaluator::suite::figures::learning_curves(&curves, &out.join("learning_curves"))?;
        evaluator::suite::figures::pareto(&pareto, &out.join("pareto"))?;
        if let Some(r) = &sweeps {
            evaluator::suite::figures::sweep_curves(r, &out.join("sweeps"))?;
        }
        let study = json!({
            "preset": p.name, "task": task, "runs": p.cells().iter().filter(|c| c.task == task).count(),
            "env_steps_per_run": p.env_steps_per_run(), "in_distribution": id, "representation": rep,
            "pareto": pareto.iter().map(|(m, x, y)| json!({"model": m, "id_return": x, "severe_ood_return": y})).collect::<Vec<_>>(),
            "sweeps": sweeps, "factorial_2x2": fact, "push_recovery": push,
        });
        std::fs::write(out.join("study.json"), serde_json::to_vec_pretty(&study)?)?;
        std::fs::write(out.join("report.md"), study_markdown(task, &id, &rep, &sweeps_md))?;
    }
    Ok(root)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_push_figure_needs_an_episode_that_stood_until_its_push() {
        let none = json!({ "mlp": [{ "magnitude": 1.0, "pushed": 0, "episodes": 18 }], "lstm": [{ "magnitude": 1.0, "pushed": 0, "episodes": 18 }] });
        assert!(!any_pushed(&none));
        let one = json!({ "mlp": [{ "magnitude": 1.0, "pushed": 0 }], "lstm": [{ "magnitude": 2.0, "pushed": 3 }] });
        assert!(any_pushed(&one));
        let table = push_markdown(&none);
        assert!(table.contains("| mlp | 1.000 | 0 / 18 | - | - | - | - |"), "{table}");
    }
}
