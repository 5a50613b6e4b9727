//! The study report: per-model summaries of the grid's evaluations (in-distribution, sweeps
//! with seed-paired tests, the 2x2 factorial, push recovery, representation) as one
//! [`StudySummary`] (`study.json`), its Markdown ([`markdown`], a function of the summary
//! alone: `report.md`) and the figures, rewritten from whatever has been evaluated so far.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use evaluator::report::{
    BOOTSTRAP_RESAMPLES, Effect, IdSummary, Input, PushSummaryRow, RepresentationSummary, SeedStats, SweepReport,
    any_pushed, id_summary, push_summary, representation_summary,
};
use evaluator::suite::SuiteReport;
use evaluator::walking::WalkingEval;
use learner::metrics::IterationMetrics;
use serde::{Deserialize, Serialize};

use super::{Cell, Preset};

pub use evaluator::suite::figures::Curves;

/// The study's report of one task (`study.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudySummary {
    /// Study preset.
    pub preset: String,
    /// Task preset.
    pub task: String,
    /// Runs of the task in the grid.
    pub runs: usize,
    /// Runs with their sweep suite evaluated.
    #[serde(default)]
    pub evaluated: usize,
    /// Seeds that every model has evaluated (the seeds the paired tests use).
    #[serde(default)]
    pub seeds_complete: Vec<u64>,
    /// Env steps of one run.
    pub env_steps_per_run: u64,
    /// Per model, the in-distribution evaluations over its seeds.
    pub in_distribution: BTreeMap<String, IdSummary>,
    /// Per model, the representation metrics over its seeds.
    pub representation: BTreeMap<String, RepresentationSummary>,
    /// One point per run with both returns.
    pub pareto: Vec<ParetoPoint>,
    /// The sweeps over models x seeds (from two complete seeds on).
    pub sweeps: Option<SweepReport>,
    /// The 2x2 factorial on the in-distribution and severe-OOD returns, when the grid has its
    /// four arms.
    pub factorial_2x2: Option<BTreeMap<String, FactorialOutcome>>,
    /// Per model, push recovery per magnitude over its seeds.
    pub push_recovery: BTreeMap<String, Vec<PushSummaryRow>>,
}

/// A run's in-distribution return against its severe-OOD return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParetoPoint {
    /// Model.
    pub model: String,
    /// In-distribution mean return.
    pub id_return: f64,
    /// Mean over sweeps of the severe mean return.
    pub severe_ood_return: f64,
}

/// One outcome of the study's factorial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum FactorialOutcome {
    /// The three effects.
    Effects {
        /// Bottleneck main effect.
        bottleneck: Effect,
        /// Aux-loss main effect.
        aux: Effect,
        /// Interaction.
        interaction: Effect,
    },
    /// Why it could not be computed.
    Unavailable {
        /// The reason.
        unavailable: String,
    },
}

/// `path` parsed as `T`; `None` when the file does not exist (not evaluated yet), an error
/// naming the file when it does not parse.
fn read_if_present<T: serde::de::DeserializeOwned>(path: &Path) -> anyhow::Result<Option<T>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    Ok(Some(
        serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", path.display()))?,
    ))
}

/// Each run of `task` in grid order with its parsed `runs/<run>/eval/<file>`; runs without the
/// file (not evaluated yet) are left out.
fn evaluations<T: serde::de::DeserializeOwned>(p: &Preset, task: &str, file: &str) -> anyhow::Result<Vec<(Cell, T)>> {
    let mut out = Vec::new();
    for c in p.cells().into_iter().filter(|c| c.task == task) {
        let path = PathBuf::from("runs").join(c.run_name(p.name)).join("eval").join(file);
        if let Some(v) = read_if_present(&path)? {
            out.push((c, v));
        }
    }
    Ok(out)
}

/// Per model, one curve per seed of (env steps, mean return) from the runs' `metrics.jsonl`
/// (lines that do not parse, or without a return, are left out).
fn learning_curves(p: &Preset, task: &str) -> Curves {
    let mut curves = Curves::new();
    for cell in p.cells().iter().filter(|c| c.task == task) {
        let path = PathBuf::from("runs").join(cell.run_name(p.name)).join("metrics.jsonl");
        let Ok(text) = std::fs::read_to_string(&path) else {
            continue;
        };
        let pts: Vec<(f64, f64)> = text
            .lines()
            .filter_map(|l| serde_json::from_str::<IterationMetrics>(l).ok())
            .filter_map(|l| Some((l.env_steps as f64, l.episode.mean_return?)))
            .collect();
        curves.entry(cell.model.to_string()).or_default().push(pts);
    }
    curves
}

/// (model, seed, in-distribution return, severe-OOD return averaged over sweeps) of one run.
struct SeedReturns {
    model: String,
    seed: u64,
    id_return: f64,
    severe: Option<f64>,
}

/// Per run with an in-distribution evaluation, its returns.
fn per_seed_returns(ids: &[(Cell, WalkingEval)], suites: &[(Cell, SuiteReport)]) -> Vec<SeedReturns> {
    let severe_of = |cell: &Cell| -> Option<f64> {
        let (_, suite) = suites.iter().find(|(c, _)| c == cell)?;
        let v: Vec<f64> = suite
            .sweeps
            .iter()
            .flatten()
            .filter_map(|s| s.derived.severe_mean)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    ids.iter()
        .map(|(cell, id)| SeedReturns {
            model: cell.model.to_string(),
            seed: cell.seed,
            id_return: id.mean_return,
            severe: severe_of(cell),
        })
        .collect()
}

/// The study's 2x2 factorial (DynaMITE = bottleneck + aux, `no_aux` = bottleneck, `aux_only` =
/// aux, `no_latent` = neither), paired by seed, on the in-distribution and the severe-OOD return
/// of `rows`; `None` unless the grid has all four arms.
fn factorial(p: &Preset, rows: &[SeedReturns]) -> Option<BTreeMap<String, FactorialOutcome>> {
    const ARMS: [&str; 4] = ["dynamite", "no_aux", "aux_only", "no_latent"];
    if !ARMS.iter().all(|a| p.groups.iter().any(|(m, _)| m == a)) {
        return None;
    }
    let arm = |name: &str, severe: bool| -> Vec<(u64, f64)> {
        rows.iter()
            .filter(|r| r.model == name)
            .filter_map(|r| Some((r.seed, if severe { r.severe? } else { r.id_return })))
            .collect()
    };
    let mut out = BTreeMap::new();
    for (name, severe) in [("in_distribution_return", false), ("severe_ood_return", true)] {
        let [a, b, c, d] = ARMS.map(|m| arm(m, severe));
        let outcome = match evaluator::stats::factorial_2x2(&a, &b, &c, &d) {
            Ok(f) => FactorialOutcome::Effects {
                bottleneck: (&f.bottleneck).into(),
                aux: (&f.aux).into(),
                interaction: (&f.interaction).into(),
            },
            Err(e) => FactorialOutcome::Unavailable {
                unavailable: e.to_string(),
            },
        };
        out.insert(name.to_string(), outcome);
    }
    Some(out)
}

fn fmt_num(x: f64) -> String {
    evaluator::suite::fixed(x, 3)
}

fn factorial_markdown(f: &BTreeMap<String, FactorialOutcome>) -> String {
    let mut s = String::from(
        "## 2x2 factorial (bottleneck x aux loss, paired by seed)\n\n| outcome | effect | estimate | t | p | d_z |\n| --- | --- | ---: | ---: | ---: | ---: |\n",
    );
    for (outcome, v) in f {
        let (bottleneck, aux, interaction) = match v {
            FactorialOutcome::Unavailable { unavailable } => {
                let _ = writeln!(s, "| {outcome} | unavailable: {unavailable} | | | | |");
                continue;
            }
            FactorialOutcome::Effects {
                bottleneck,
                aux,
                interaction,
            } => (bottleneck, aux, interaction),
        };
        for (effect, e) in [("bottleneck", bottleneck), ("aux", aux), ("interaction", interaction)] {
            let _ = writeln!(
                s,
                "| {outcome} | {effect} | {} | {} | {} | {} |",
                fmt_num(e.effect),
                fmt_num(e.t),
                fmt_num(e.p),
                fmt_num(e.d_z)
            );
        }
    }
    s
}

/// The push-recovery table: one row per (model, magnitude).
fn push_markdown(push: &BTreeMap<String, Vec<PushSummaryRow>>) -> String {
    let mut s = String::from(
        "## Push recovery (means over seeds [95 % t-interval]; a fall is a failure, never a recovery)\n\n\
         Rates are over the episodes still standing at the push (`pushed`, summed over seeds); an \
         episode that fell before it is not pushed, and with none pushed there is no rate (`-`).\n\n\
         | model | push (m/s) | pushed / episodes | recovery rate | fall rate | recovery time of the recovered (s) | peak error (m/s) |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for (model, rows) in push {
        for r in rows {
            let _ = writeln!(
                s,
                "| {model} | {} | {} / {} | {} | {} | {} | {} |",
                fmt_num(r.magnitude),
                r.pushed,
                r.episodes,
                r.recovery_rate.with_ci(),
                r.fall_rate.with_ci(),
                r.mean_recovery_s.with_ci(),
                r.mean_peak_error.with_ci()
            );
        }
    }
    s
}

/// The walking table.
fn walking_markdown(s: &mut String, id: &BTreeMap<String, IdSummary>) {
    let _ = writeln!(
        s,
        "## Walking: the in-distribution criterion (nominal dynamics) and walking under randomization\n"
    );
    let _ = writeln!(
        s,
        "| model | mean return | return, bootstrap | time-out fraction | tracking error (m/s) | walking seeds | walking under randomization | both |"
    );
    let _ = writeln!(s, "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let count = |n: Option<usize>| n.map_or_else(|| "-".into(), |n| n.to_string());
    for (model, v) in id {
        let _ = writeln!(
            s,
            "| {model} | {} | {} | {} | {} | {} | {} | {} |",
            v.mean_return.with_ci(),
            v.mean_return.bootstrap(),
            v.timeout_fraction.with_ci(),
            v.tracking_error_xy.with_ci(),
            v.walking,
            count(v.walking_under_randomization),
            count(v.walking_both)
        );
    }
}

/// The representation table (nothing without an analysed representation).
fn representation_markdown(s: &mut String, rep: &BTreeMap<String, RepresentationSummary>) {
    if rep.is_empty() {
        return;
    }
    let _ = writeln!(
        s,
        "\n## Representation (ridge probe R² grouped by episode; disentanglement)\n"
    );
    let _ = writeln!(
        s,
        "| model | ridge R² per target | MLP-probe R² per target | MIG | DCI-D | SAP | effective rank |"
    );
    let _ = writeln!(s, "| --- | --- | --- | ---: | ---: | ---: | ---: |");
    for (model, v) in rep {
        let per_target = |targets: &BTreeMap<String, SeedStats>| -> String {
            targets
                .iter()
                .map(|(k, x)| match x.mean {
                    Some(m) => format!("{k} {m:.2}"),
                    None => format!("{k} -"),
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        let _ = writeln!(
            s,
            "| {model} | {} | {} | {} | {} | {} | {} |",
            per_target(&v.ridge_r2),
            per_target(&v.mlp_r2),
            v.mig.with_ci(),
            v.dci_disentanglement.with_ci(),
            v.sap.with_ci(),
            v.effective_rank.with_ci()
        );
    }
}

/// The study's Markdown (`report.md`): walking table, representation table, the sweep report
/// with its paired tests, the factorial and push recovery.
pub fn markdown(study: &StudySummary) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Study report: task `{}`\n\nMeans over seeds [95 % t-interval]; the return also \
         with its 95 % percentile bootstrap interval over seeds ({BOOTSTRAP_RESAMPLES} resamples). \
         Figures: `learning_curves`, `pareto`, `sweeps`, `push_recovery` (PNG and SVG).\n",
        study.task
    );
    walking_markdown(&mut s, &study.in_distribution);
    representation_markdown(&mut s, &study.representation);
    let progress = format!(
        "{} of {} runs evaluated; seeds with every model: {:?}",
        study.evaluated, study.runs, study.seeds_complete
    );
    let mut sweeps_md = match &study.sweeps {
        Some(r) => format!("{progress}\n\n{}", evaluator::report::markdown(r)),
        None => format!("{progress}. Sweep tables and paired tests need two such seeds."),
    };
    if let Some(f) = &study.factorial_2x2 {
        sweeps_md = format!("{sweeps_md}\n{}", factorial_markdown(f));
    }
    if !study.push_recovery.is_empty() {
        let figure = if any_pushed(&study.push_recovery) {
            ""
        } else {
            "\nNo episode of any model stood until its push, so there is no push-recovery figure.\n"
        };
        sweeps_md = format!("{sweeps_md}\n{}{figure}", push_markdown(&study.push_recovery));
    }
    let _ = writeln!(s, "\n{sweeps_md}");
    s
}

/// The seeds every one of `n_models` models has a suite for, ascending.
fn complete_seeds(inputs: &[Input], n_models: usize) -> Vec<u64> {
    let mut seeds: Vec<u64> = inputs.iter().map(|i| i.seed).collect();
    seeds.sort_unstable();
    seeds.dedup();
    seeds
        .into_iter()
        .filter(|s| inputs.iter().filter(|i| i.seed == *s).count() == n_models)
        .collect()
}

/// The summary of `task` from the grid's evaluations so far.
fn summarize_task(p: &Preset, task: &str) -> anyhow::Result<StudySummary> {
    let suites: Vec<(Cell, SuiteReport)> = evaluations(p, task, "all/suite.json")?;
    let ids: Vec<(Cell, WalkingEval)> = evaluations(p, task, "id.json")?;
    let reps: Vec<(Cell, SuiteReport)> = evaluations(p, task, "representation/suite.json")?;
    let mut inputs: Vec<Input> = suites
        .iter()
        .map(|(cell, suite)| Input {
            model: cell.model.to_string(),
            seed: cell.seed,
            suite: suite.clone(),
        })
        .collect();
    // The report compares its first model with each other one: DynaMITE against the baselines.
    inputs.sort_by_key(|i| i.model != "dynamite");
    let returns = per_seed_returns(&ids, &suites);
    let pareto = returns
        .iter()
        .filter_map(|r| {
            Some(ParetoPoint {
                model: r.model.clone(),
                id_return: r.id_return,
                severe_ood_return: r.severe?,
            })
        })
        .collect();
    // Paired tests need every model at each seed: a partial study reports the seeds every
    // model has finished (never a re-pairing of what happens to exist).
    let evaluated = inputs.len();
    let seeds_complete = complete_seeds(&inputs, p.groups.len());
    inputs.retain(|i| seeds_complete.contains(&i.seed));
    let sweeps = if seeds_complete.len() >= 2 {
        Some(evaluator::report::aggregate(&inputs)?)
    } else {
        None
    };
    Ok(StudySummary {
        preset: p.name.into(),
        task: task.into(),
        runs: p.cells().iter().filter(|c| c.task == task).count(),
        evaluated,
        seeds_complete,
        env_steps_per_run: p.env_steps_per_run(),
        in_distribution: id_summary(ids.iter().map(|(c, id)| (c.model, id))),
        representation: representation_summary(
            reps.iter()
                .filter_map(|(c, s)| Some((c.model, s.representation.as_ref()?))),
        ),
        pareto,
        sweeps,
        factorial_2x2: factorial(p, &returns),
        push_recovery: push_summary(
            suites
                .iter()
                .filter_map(|(c, s)| Some((c.model, s.push_recovery.as_ref()?.magnitudes.as_slice()))),
        ),
    })
}

/// Writes the figures of `study` into `out` (no push figure when no episode stood until its
/// push: an empty figure would read as "recovered 0 %").
fn write_figures(p: &Preset, study: &StudySummary, out: &Path) -> anyhow::Result<()> {
    let stem = out.join("push_recovery");
    if any_pushed(&study.push_recovery) {
        evaluator::suite::figures::push_curves(&study.push_recovery, &stem)?;
    } else {
        for ext in ["png", "svg"] {
            let _ = std::fs::remove_file(stem.with_extension(ext));
        }
    }
    let curves = learning_curves(p, &study.task);
    evaluator::suite::figures::learning_curves(&curves, &out.join("learning_curves"))?;
    let pareto: Vec<(String, f64, f64)> = study
        .pareto
        .iter()
        .map(|q| (q.model.clone(), q.id_return, q.severe_ood_return))
        .collect();
    evaluator::suite::figures::pareto(&pareto, &out.join("pareto"))?;
    if let Some(r) = &study.sweeps {
        evaluator::suite::figures::sweep_curves(r, &out.join("sweeps"))?;
    }
    Ok(())
}

/// Writes the report of every task from what has been evaluated so far.
pub fn write_report(p: &Preset) -> anyhow::Result<PathBuf> {
    let root = PathBuf::from("runs").join(format!("study-{}", p.name)).join("report");
    for &task in &p.tasks {
        let out = root.join(task);
        std::fs::create_dir_all(&out)?;
        let study = summarize_task(p, task)?;
        write_figures(p, &study, &out)?;
        std::fs::write(out.join("study.json"), spec::json::pretty(&study))?;
        std::fs::write(out.join("report.md"), markdown(&study))?;
    }
    Ok(root)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(magnitude: f64, pushed: u64) -> PushSummaryRow {
        let none = SeedStats::of(&[]);
        PushSummaryRow {
            magnitude,
            pushed,
            episodes: 18,
            recovery_rate: none,
            fall_rate: none,
            mean_recovery_s: none,
            mean_peak_error: none,
        }
    }

    #[test]
    fn a_push_figure_needs_an_episode_that_stood_until_its_push() {
        let none: BTreeMap<String, Vec<PushSummaryRow>> = [
            ("mlp".to_string(), vec![row(1.0, 0)]),
            ("lstm".to_string(), vec![row(1.0, 0)]),
        ]
        .into();
        assert!(!any_pushed(&none));
        let one: BTreeMap<String, Vec<PushSummaryRow>> = [
            ("mlp".to_string(), vec![row(1.0, 0)]),
            ("lstm".to_string(), vec![row(2.0, 3)]),
        ]
        .into();
        assert!(any_pushed(&one));
        let table = push_markdown(&none);
        assert!(table.contains("| mlp | 1.000 | 0 / 18 | - | - | - | - |"), "{table}");
    }
}
