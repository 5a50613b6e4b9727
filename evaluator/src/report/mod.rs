//! Aggregating suite results (`dynamite report`, and the study's report) of several checkpoints — models × seeds — into
//! the study's tables: per sweep level, each model's mean return over seeds with its 95 %
//! t-interval; seed-paired t-tests (matched by seed id; a missing seed, or a level missing from
//! one seed's suite, is an error) of the first model against each other model on three declared
//! endpoints per sweep — the mean return over the sweep's levels, and the fall rate and the
//! tracking error at its severe levels (the last two: every sweep runs from the reference out) —
//! with Holm–Bonferroni over one family, every sweep × endpoint × comparison; and, when the four
//! arms are given (`dynamite`, `no_aux`, `aux_only`, `no_latent`), the 2×2 factorial
//! (bottleneck × aux loss) paired by seed on the mean return over every sweep level.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::stats::{TTest, holm, paired_t, summarize};
use crate::suite::SuiteReport;
use anyhow::Context;
use serde::{Deserialize, Serialize};

mod seeds;

pub use seeds::{
    BOOTSTRAP_RESAMPLES, IdSummary, PushSummaryRow, RepresentationSummary, SeedStats, any_pushed, id_summary,
    push_summary, representation_summary,
};

/// One parsed input.
#[derive(Debug, Clone)]
pub struct Input {
    /// Model name.
    pub model: String,
    /// Seed id.
    pub seed: u64,
    /// The suite result.
    pub suite: SuiteReport,
}

/// The sweeps' report over models x seeds (`report.json`, and `study.json`'s `sweeps`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepReport {
    /// Models in input order (the first is compared with each other).
    pub models: Vec<String>,
    /// One row per (sweep, level).
    pub rows: Vec<SweepRow>,
    /// The paired tests, Holm-adjusted over all of them.
    pub tests: Vec<PairedTest>,
    /// Tests in the Holm family (0 in reports written before the one declared family, whose
    /// Holm families were each sweep's comparisons).
    #[serde(default)]
    pub family_size: usize,
    /// The 2x2 factorial, when its four arms are given.
    pub factorial_2x2: Option<Factorial>,
}

/// One sweep level: each model's mean return over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// Sweep name.
    pub sweep: String,
    /// Level index.
    pub level: usize,
    /// Level label.
    pub label: String,
    /// Per model.
    pub models: BTreeMap<String, LevelStats>,
}

/// A level's mean return over seeds (spread and interval from two seeds on).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LevelStats {
    /// Seeds.
    pub n: usize,
    /// Mean over seeds (the one value below two seeds).
    pub mean: Option<f64>,
    /// Standard deviation over seeds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sd: Option<f64>,
    /// 95 % t-interval.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ci95: Option<[f64; 2]>,
}

/// One seed-paired t-test of the first model against another on one endpoint of one sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedTest {
    /// Sweep name.
    pub sweep: String,
    /// Endpoint (`mean_return`, `severe_fall_rate`, `severe_tracking_error`; reports written
    /// before the endpoints were declared tested the mean return only).
    #[serde(default = "mean_return_endpoint")]
    pub endpoint: String,
    /// The first model.
    pub a: String,
    /// The other.
    pub b: String,
    /// Mean of a - b over seeds.
    #[serde(with = "spec::json::nan_as_null")]
    pub mean_diff: f64,
    /// t statistic.
    #[serde(with = "spec::json::nan_as_null")]
    pub t: f64,
    /// Degrees of freedom.
    #[serde(with = "spec::json::nan_as_null")]
    pub df: f64,
    /// Two-sided p-value.
    #[serde(with = "spec::json::nan_as_null")]
    pub p: f64,
    /// Holm-adjusted over the family.
    #[serde(with = "spec::json::nan_as_null")]
    pub p_holm: f64,
    /// Cohen's d_z.
    #[serde(with = "spec::json::nan_as_null")]
    pub cohens_dz: f64,
}

fn mean_return_endpoint() -> String {
    ENDPOINTS[0].into()
}

/// The 2x2 factorial on the mean return over every sweep level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Factorial {
    /// The outcome analysed.
    pub outcome: String,
    /// Bottleneck main effect.
    pub bottleneck: Effect,
    /// Aux-loss main effect.
    pub aux: Effect,
    /// Their interaction.
    pub interaction: Effect,
}

/// One effect of a factorial, paired by seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Effect {
    /// Estimate.
    #[serde(with = "spec::json::nan_as_null")]
    pub effect: f64,
    /// t statistic.
    #[serde(with = "spec::json::nan_as_null")]
    pub t: f64,
    /// Degrees of freedom.
    #[serde(with = "spec::json::nan_as_null")]
    pub df: f64,
    /// Two-sided p-value.
    #[serde(with = "spec::json::nan_as_null")]
    pub p: f64,
    /// Cohen's d_z.
    #[serde(with = "spec::json::nan_as_null")]
    pub d_z: f64,
}

impl From<&TTest> for Effect {
    fn from(t: &TTest) -> Self {
        Self {
            effect: t.mean_diff,
            t: t.t,
            df: t.df,
            p: t.p,
            d_z: t.effect,
        }
    }
}

/// One level's outcomes.
#[derive(Debug, Clone)]
struct LevelResult {
    label: String,
    mean_return: f64,
    fall_rate: f64,
    tracking_error: Option<f64>,
}

/// (sweep, level index) -> that level's outcomes.
type Levels = BTreeMap<(String, usize), LevelResult>;

/// Every (sweep, level) of a suite with a mean return.
fn levels_of(suite: &SuiteReport) -> Levels {
    let mut out = BTreeMap::new();
    for sw in suite.sweeps.iter().flatten() {
        for (i, l) in sw.levels.iter().enumerate() {
            if let Some(m) = l.mean_return {
                out.insert(
                    (sw.name.clone(), i),
                    LevelResult {
                        label: l.label.clone(),
                        mean_return: m,
                        fall_rate: l.fall_rate,
                        tracking_error: l.tracking_error_xy,
                    },
                );
            }
        }
    }
    out
}

/// The declared endpoints of a sweep: (name, value of one seed's suite), None where a suite
/// lacks the quantity.
const ENDPOINTS: [&str; 3] = ["mean_return", "severe_fall_rate", "severe_tracking_error"];

/// Endpoint `endpoint` of `sweep` in one seed's levels.
fn endpoint(levels: &Levels, sweep: &str, endpoint: &str) -> Option<f64> {
    let of_sweep: Vec<&LevelResult> = levels.iter().filter(|(k, _)| k.0 == sweep).map(|(_, v)| v).collect();
    let severe = &of_sweep[of_sweep.len().saturating_sub(2)..];
    let mean = |v: Vec<Option<f64>>| -> Option<f64> {
        let v: Option<Vec<f64>> = v.into_iter().collect();
        v.filter(|v| !v.is_empty())
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
    };
    match endpoint {
        "mean_return" => mean(of_sweep.iter().map(|l| Some(l.mean_return)).collect()),
        "severe_fall_rate" => mean(severe.iter().map(|l| Some(l.fall_rate)).collect()),
        _ => mean(severe.iter().map(|l| l.tracking_error).collect()),
    }
}

/// Builds the report from inputs.
pub fn aggregate(inputs: &[Input]) -> anyhow::Result<SweepReport> {
    let mut models: Vec<String> = Vec::new();
    for i in inputs {
        if !models.contains(&i.model) {
            models.push(i.model.clone());
        }
    }
    // model -> seed -> (sweep, level) -> outcomes
    let mut table: BTreeMap<&str, BTreeMap<u64, Levels>> = BTreeMap::new();
    for i in inputs {
        if table
            .entry(&i.model)
            .or_default()
            .insert(i.seed, levels_of(&i.suite))
            .is_some()
        {
            anyhow::bail!("{} seed {} given twice", i.model, i.seed);
        }
    }
    let mut levels: BTreeMap<(String, usize), String> = BTreeMap::new();
    for seeds in table.values() {
        for per in seeds.values() {
            for (k, l) in per {
                levels.insert(k.clone(), l.label.clone());
            }
        }
    }
    // Every suite must have every level: a mean over the levels present would compare a seed
    // that lacks the severe levels with one that has them.
    for (model, seeds) in &table {
        for (seed, per) in seeds {
            if let Some(((sweep, li), label)) = levels.iter().find(|(k, _)| !per.contains_key(*k)) {
                anyhow::bail!("{model} seed {seed}: the suite lacks sweep `{sweep}` level {li} (`{label}`)");
            }
        }
    }
    let mut rows = Vec::new();
    for ((sweep, li), label) in &levels {
        let mut cells = BTreeMap::new();
        for m in &models {
            let values: Vec<f64> = table[m.as_str()]
                .values()
                .filter_map(|per| per.get(&(sweep.clone(), *li)).map(|x| x.mean_return))
                .collect();
            cells.insert(
                m.clone(),
                match summarize(&values, 0.95) {
                    Ok(s) => LevelStats {
                        n: s.n,
                        mean: Some(s.mean),
                        sd: Some(s.sd),
                        ci95: Some([s.ci_low, s.ci_high]),
                    },
                    Err(_) => LevelStats {
                        n: values.len(),
                        mean: values.first().copied(),
                        sd: None,
                        ci95: None,
                    },
                },
            );
        }
        rows.push(SweepRow {
            sweep: sweep.clone(),
            level: *li,
            label: label.clone(),
            models: cells,
        });
    }
    let sweeps: Vec<String> = levels
        .keys()
        .map(|(s, _)| s.clone())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .collect();
    // One family: every sweep x endpoint x comparison.
    let base = &models[0];
    let mut family = Vec::new();
    for sweep in &sweeps {
        for ep in ENDPOINTS {
            let per_seed = |m: &str| -> Vec<(u64, f64)> {
                table[m]
                    .iter()
                    .filter_map(|(seed, per)| Some((*seed, endpoint(per, sweep, ep)?)))
                    .collect()
            };
            let a = per_seed(base);
            if a.len() < table[base.as_str()].len() {
                continue; // the suites do not carry this endpoint
            }
            for other in models.iter().skip(1) {
                let b = per_seed(other);
                if b.len() < table[other.as_str()].len() {
                    continue;
                }
                let t = paired_t((base, &a), (other, &b))
                    .with_context(|| format!("sweep {sweep} {ep}: {base} vs {other}"))?;
                family.push((sweep.clone(), ep, other.clone(), t));
            }
        }
    }
    let adjusted = holm(&family.iter().map(|f| f.3.p).collect::<Vec<_>>());
    let tests: Vec<PairedTest> = family
        .into_iter()
        .zip(adjusted)
        .map(|((sweep, ep, other, t), p_holm)| PairedTest {
            sweep,
            endpoint: ep.into(),
            a: base.clone(),
            b: other,
            mean_diff: t.mean_diff,
            t: t.t,
            df: t.df,
            p: t.p,
            p_holm,
            cohens_dz: t.effect,
        })
        .collect();
    let factorial = factorial(&table)?;
    Ok(SweepReport {
        models: models.clone(),
        rows,
        family_size: tests.len(),
        tests,
        factorial_2x2: factorial,
    })
}

/// The 2×2 factorial on each seed's mean return over every sweep level, when all four arms are
/// present (None otherwise).
fn factorial(table: &BTreeMap<&str, BTreeMap<u64, Levels>>) -> anyhow::Result<Option<Factorial>> {
    const ARMS: [&str; 4] = ["dynamite", "no_aux", "aux_only", "no_latent"];
    if !ARMS.iter().all(|a| table.contains_key(a)) {
        return Ok(None);
    }
    let arm = |name: &str| -> Vec<(u64, f64)> {
        table[name]
            .iter()
            .map(|(seed, per)| {
                (
                    *seed,
                    per.values().map(|l| l.mean_return).sum::<f64>() / per.len().max(1) as f64,
                )
            })
            .collect()
    };
    let [a, b, c, d] = ARMS.map(arm);
    let f = crate::stats::factorial_2x2(&a, &b, &c, &d).context("the 2x2 factorial")?;
    Ok(Some(Factorial {
        outcome: "mean return over every sweep level".into(),
        bottleneck: (&f.bottleneck).into(),
        aux: (&f.aux).into(),
        interaction: (&f.interaction).into(),
    }))
}

/// A table cell with two decimals (`-` when not a number).
fn f2(x: f64) -> String {
    if x.is_finite() { format!("{x:.2}") } else { "-".into() }
}

/// The report as Markdown.
pub fn markdown(report: &SweepReport) -> String {
    let mut s = String::new();
    let models = &report.models;
    let f = |x: Option<f64>| x.map_or_else(|| "-".into(), f2);
    let _ = writeln!(
        s,
        "# Report: mean return per sweep level (mean over seeds [95% t-interval])\n"
    );
    let _ = writeln!(s, "| sweep | level | {} |", models.join(" | "));
    let _ = writeln!(s, "| --- | --- |{}", " ---: |".repeat(models.len()));
    for r in &report.rows {
        let cells: Vec<String> = models
            .iter()
            .map(|m| {
                let c = r.models.get(m);
                let n = c.map_or_else(|| "null".to_string(), |c| c.n.to_string());
                let ci = c.and_then(|c| c.ci95);
                format!(
                    "{} [{}, {}] (n={n})",
                    f(c.and_then(|c| c.mean)),
                    f(ci.map(|c| c[0])),
                    f(ci.map(|c| c[1]))
                )
            })
            .collect();
        let _ = writeln!(s, "| {} | {} | {} |", r.sweep, r.label, cells.join(" | "));
    }
    let _ = writeln!(
        s,
        "\n## Paired t-tests by seed (one Holm family of {} tests: every sweep x endpoint x comparison)\n\n\
         Endpoints: mean return over the sweep's levels; fall rate and tracking error at its two \
         severe levels.\n",
        report.family_size
    );
    let _ = writeln!(
        s,
        "| sweep | endpoint | comparison | mean diff | t | df | p | p (Holm) | d_z |"
    );
    let _ = writeln!(s, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |");
    for t in &report.tests {
        let _ = writeln!(
            s,
            "| {} | {} | {} vs {} | {} | {} | {} | {:.4} | {:.4} | {} |",
            t.sweep,
            t.endpoint,
            t.a,
            t.b,
            f2(t.mean_diff),
            f2(t.t),
            f2(t.df),
            t.p,
            t.p_holm,
            f2(t.cohens_dz)
        );
    }
    if let Some(fact) = &report.factorial_2x2 {
        let _ = writeln!(
            s,
            "\n## 2x2 factorial (bottleneck x aux loss, paired by seed; {})\n\n| effect | estimate | t | p | d_z |\n| --- | ---: | ---: | ---: | ---: |",
            fact.outcome
        );
        for (effect, e) in [
            ("bottleneck", &fact.bottleneck),
            ("aux", &fact.aux),
            ("interaction", &fact.interaction),
        ] {
            let p = if e.p.is_finite() {
                format!("{:.4}", e.p)
            } else {
                "-".into()
            };
            let _ = writeln!(s, "| {effect} | {} | {} | {p} | {} |", f2(e.effect), f2(e.t), f2(e.d_z));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::suite::{Derived, LevelResult as Level, SweepResult};

    fn level(label: String, mean_return: f64, fall_rate: f64, tracking: f64) -> Level {
        Level {
            label,
            x: 0.0,
            episodes: 6,
            mean_return: Some(mean_return),
            sd_return: None,
            ci95_return: None,
            fall_rate,
            tracking_error_xy: Some(tracking),
            mean_length: 1000.0,
        }
    }

    fn sweep(name: &str, levels: Vec<Level>) -> SweepResult {
        SweepResult {
            name: name.into(),
            x_label: String::new(),
            levels,
            derived: Derived {
                sensitivity: None,
                severe_mean: None,
                worst_case: None,
                degradation: None,
                retention: None,
            },
        }
    }

    fn suite_of(sweeps: Vec<SweepResult>) -> SuiteReport {
        SuiteReport {
            sweeps: Some(sweeps),
            ..SuiteReport::new("v000001", 1, 6, 42)
        }
    }

    /// One sweep of the given mean returns; fall rate and tracking error vary with the return,
    /// so their endpoints have a spread over seeds.
    fn suite(returns: &[f64]) -> SuiteReport {
        let levels = returns
            .iter()
            .enumerate()
            .map(|(i, r)| level(format!("L{i}"), *r, 0.01 * r, 0.02 * r))
            .collect();
        suite_of(vec![sweep("friction", levels)])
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
        let t = &r.tests[0];
        assert_eq!(t.endpoint, "mean_return");
        // Per-seed means over levels: dynamite 9, 10.5, 9; mlp 7.5, 8, 7.5 -> diffs 1.5, 2.5, 1.5.
        assert!((t.mean_diff - 11.0 / 6.0).abs() < 1e-12);
        assert_eq!(r.rows[0].models["mlp"].n, 3);
        let err = aggregate(&inputs[..5]).expect_err("seed 2 of mlp missing");
        assert!(format!("{err:#}").contains("seed 2"), "{err:#}");
    }

    #[test]
    fn a_level_missing_from_one_seeds_suite_is_an_error() {
        let mut inputs: Vec<Input> = (1..=3)
            .flat_map(|seed| {
                ["dynamite", "mlp"].map(|m| Input {
                    model: m.into(),
                    seed,
                    suite: suite(&[10.0, 8.0, 6.0]),
                })
            })
            .collect();
        assert!(aggregate(&inputs).is_ok());
        inputs[3].suite = suite(&[10.0, 8.0]);
        let err = aggregate(&inputs).expect_err("mlp seed 2 lacks the severe level");
        assert!(
            format!("{err:#}").contains("mlp seed 2") && format!("{err:#}").contains("level 2"),
            "{err:#}"
        );
    }

    fn suite_with(returns: &[f64], falls: &[f64]) -> SuiteReport {
        let levels = |prefix: &str, offset: f64, tracking: &dyn Fn(f64) -> f64| -> Vec<Level> {
            returns
                .iter()
                .zip(falls)
                .enumerate()
                .map(|(i, (r, f))| level(format!("{prefix}{i}"), r + offset, *f, tracking(*f)))
                .collect()
        };
        suite_of(vec![
            sweep("friction", levels("L", 0.0, &|f| 0.1 + f)),
            sweep("push", levels("P", -1.0, &|_| 0.2)),
        ])
    }

    /// Holm runs over one family: 2 sweeps x 3 endpoints x 1 comparison = 6 tests, and the
    /// fall-rate endpoint reads the two severe levels only.
    #[test]
    fn one_holm_family_covers_every_sweep_endpoint_and_comparison() {
        let inputs: Vec<Input> = (1..=3u64)
            .flat_map(|seed| {
                let s = seed as f64;
                [
                    Input {
                        model: "dynamite".into(),
                        seed,
                        suite: suite_with(&[10.0 + s, 8.0, 6.0], &[0.0, 0.2, 0.4 + 0.01 * s]),
                    },
                    Input {
                        model: "mlp".into(),
                        seed,
                        suite: suite_with(&[9.0, 7.0 + 0.5 * s, 5.0], &[0.9, 0.5, 0.6 - 0.02 * s]),
                    },
                ]
            })
            .collect();
        let r = aggregate(&inputs).expect("report");
        assert_eq!(r.family_size, 6);
        let tests = &r.tests;
        let falls = tests
            .iter()
            .find(|t| t.sweep == "friction" && t.endpoint == "severe_fall_rate")
            .expect("the fall-rate endpoint");
        // Severe levels 1 and 2 only: dynamite (0.2 + 0.4 + 0.01 s) / 2, mlp (0.5 + 0.6 - 0.02 s) / 2;
        // mean over seeds of the difference: (0.6 - 1.1 + 0.03 * 2) / 2 = -0.22.
        assert!((falls.mean_diff + 0.22).abs() < 1e-9, "{falls:?}");
        let p: Vec<f64> = tests.iter().map(|t| t.p).collect();
        let p_holm: Vec<f64> = tests.iter().map(|t| t.p_holm).collect();
        assert_eq!(p_holm, crate::stats::holm(&p), "adjusted over the whole family");
        assert!(r.factorial_2x2.is_none(), "no factorial without its four arms");
    }

    #[test]
    fn the_factorial_is_computed_when_its_four_arms_are_given() {
        // Per-seed means (mean return over levels): bottleneck adds 2, aux adds 1, no interaction.
        let arms = [
            ("dynamite", 3.0),
            ("no_aux", 2.0),
            ("aux_only", 1.0),
            ("no_latent", 0.0),
        ];
        let inputs: Vec<Input> = (1..=3u64)
            .flat_map(|seed| {
                arms.map(|(m, v)| Input {
                    model: m.into(),
                    seed,
                    suite: suite(&[v + seed as f64 * 0.1 + if m == "dynamite" { 0.01 * seed as f64 } else { 0.0 }]),
                })
            })
            .collect();
        let r = aggregate(&inputs).expect("report");
        let f = r.factorial_2x2.as_ref().expect("the factorial");
        let (bottleneck, aux) = (f.bottleneck.effect, f.aux.effect);
        assert!((bottleneck - 2.01).abs() < 0.02 && (aux - 1.01).abs() < 0.02, "{f:?}");
        let mut missing = inputs.clone();
        missing.retain(|i| !(i.model == "aux_only" && i.seed == 2));
        assert!(aggregate(&missing).is_err(), "an arm missing a seed is an error");
    }
}
