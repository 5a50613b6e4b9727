//! Per-model summaries over seeds of single-run evaluations: a value's mean with its t- and
//! bootstrap intervals ([`SeedStats`]), and the in-distribution, push-recovery and
//! representation summaries the study report tabulates.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::stats::summarize;
use crate::suite::{MagnitudeRow, RepresentationResult, fixed, fixed_opt};
use crate::walking::WalkingEval;

/// Bootstrap resamples of a per-seed mean, and the seed of their draws (fixed: a report is a
/// function of its runs).
pub const BOOTSTRAP_RESAMPLES: usize = 10_000;
const BOOTSTRAP_SEED: u64 = 0;

/// A per-seed value's mean over seeds with its 95 % t-interval and its 95 % percentile
/// bootstrap interval (both `None` below two seeds). With few seeds the bootstrap interval is
/// narrower than the t-interval: it cannot see beyond the observed seeds, which is why both are
/// reported.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SeedStats {
    /// Mean over seeds (the one value below two seeds; `None` without any).
    pub mean: Option<f64>,
    /// 95 % t-interval.
    pub ci95: Option<[f64; 2]>,
    /// 95 % percentile bootstrap interval.
    pub bootstrap95: Option<[f64; 2]>,
    /// Seeds.
    pub n: usize,
}

impl SeedStats {
    /// The statistics of per-seed values `x`.
    pub fn of(x: &[f64]) -> Self {
        let bootstrap95 = crate::stats::bootstrap_mean_ci(x, 0.95, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
            .ok()
            .map(|(lo, hi)| [lo, hi]);
        match summarize(x, 0.95) {
            Ok(s) => Self {
                mean: Some(s.mean),
                ci95: Some([s.ci_low, s.ci_high]),
                bootstrap95,
                n: x.len(),
            },
            Err(_) => Self {
                mean: x.first().copied(),
                ci95: None,
                bootstrap95: None,
                n: x.len(),
            },
        }
    }

    /// `mean [t-interval]` with three decimals.
    pub fn with_ci(&self) -> String {
        match self.ci95 {
            Some([lo, hi]) => format!("{} [{}, {}]", fixed_opt(self.mean, 3), fixed(lo, 3), fixed(hi, 3)),
            None => fixed_opt(self.mean, 3),
        }
    }

    /// The bootstrap interval, `[lo, hi]` (`-` without one).
    pub fn bootstrap(&self) -> String {
        match self.bootstrap95 {
            Some([lo, hi]) => format!("[{}, {}]", fixed(lo, 3), fixed(hi, 3)),
            None => "-".into(),
        }
    }
}

/// One model's in-distribution evaluations over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IdSummary {
    /// Mean return.
    pub mean_return: SeedStats,
    /// Fraction of time-outs.
    pub timeout_fraction: SeedStats,
    /// Tracking error (seeds that measured it).
    pub tracking_error_xy: SeedStats,
    /// Mean episode length.
    pub mean_length: SeedStats,
    /// Seeds that walk (the in-distribution criterion).
    pub walking: usize,
    /// Seeds that walk under randomization (`None` when an evaluation predates that criterion).
    #[serde(default)]
    pub walking_under_randomization: Option<usize>,
    /// Seeds that meet both.
    #[serde(default)]
    pub walking_both: Option<usize>,
}

/// The per-model summary of in-distribution evaluations (each model's seeds).
pub fn id_summary<'a>(runs: impl IntoIterator<Item = (&'a str, &'a WalkingEval)>) -> BTreeMap<String, IdSummary> {
    let mut by_model: BTreeMap<String, Vec<&WalkingEval>> = BTreeMap::new();
    for (model, id) in runs {
        by_model.entry(model.to_string()).or_default().push(id);
    }
    by_model
        .into_iter()
        .map(|(model, ids)| {
            let col = |f: fn(&WalkingEval) -> Option<f64>| {
                SeedStats::of(&ids.iter().filter_map(|v| f(v)).collect::<Vec<_>>())
            };
            // Evaluations from before the randomized criterion existed do not carry it.
            let all_randomized = ids.iter().all(|v| v.under_randomization.is_some());
            let count = |f: fn(&WalkingEval) -> bool| ids.iter().filter(|v| f(v)).count();
            let summary = IdSummary {
                mean_return: col(|v| Some(v.mean_return)),
                timeout_fraction: col(|v| Some(v.timeout_fraction)),
                tracking_error_xy: col(|v| v.tracking_error_xy),
                mean_length: col(|v| Some(v.mean_length)),
                walking: count(|v| v.walking),
                walking_under_randomization: all_randomized.then(|| count(WalkingEval::walks_under_randomization)),
                walking_both: all_randomized.then(|| count(|v| v.walking && v.walks_under_randomization())),
            };
            (model, summary)
        })
        .collect()
}

/// One push magnitude of a model's push recovery over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PushSummaryRow {
    /// Push magnitude, m/s.
    pub magnitude: f64,
    /// Pushed episodes, summed over seeds.
    pub pushed: u64,
    /// Episodes, summed over seeds.
    pub episodes: u64,
    /// Recovery rate (seeds with pushed episodes).
    pub recovery_rate: SeedStats,
    /// Fall rate.
    pub fall_rate: SeedStats,
    /// Recovery time of the recovered, s.
    pub mean_recovery_s: SeedStats,
    /// Peak tracking error, m/s.
    pub mean_peak_error: SeedStats,
}

/// Per model, per push magnitude: the push-recovery outcomes of its seeds' suites.
pub fn push_summary<'a>(
    runs: impl IntoIterator<Item = (&'a str, &'a [MagnitudeRow])>,
) -> BTreeMap<String, Vec<PushSummaryRow>> {
    let mut by_model: BTreeMap<String, Vec<&[MagnitudeRow]>> = BTreeMap::new();
    for (model, rows) in runs {
        by_model.entry(model.to_string()).or_default().push(rows);
    }
    by_model
        .into_iter()
        .map(|(model, seeds)| {
            let mut magnitudes: Vec<f64> = seeds.iter().flat_map(|rows| rows.iter().map(|r| r.magnitude)).collect();
            magnitudes.sort_by(f64::total_cmp);
            magnitudes.dedup();
            let rows = magnitudes
                .iter()
                .map(|&m| {
                    let at: Vec<&MagnitudeRow> = seeds
                        .iter()
                        .filter_map(|rows| rows.iter().find(|r| r.magnitude == m))
                        .collect();
                    let col = |f: fn(&MagnitudeRow) -> Option<f64>| {
                        SeedStats::of(&at.iter().filter_map(|r| f(r)).collect::<Vec<_>>())
                    };
                    PushSummaryRow {
                        magnitude: m,
                        pushed: at.iter().map(|r| r.pushed as u64).sum(),
                        episodes: at.iter().map(|r| r.episodes as u64).sum(),
                        recovery_rate: col(|r| r.recovery_rate),
                        fall_rate: col(|r| r.fall_rate),
                        mean_recovery_s: col(|r| r.mean_recovery_s),
                        mean_peak_error: col(|r| r.mean_peak_error),
                    }
                })
                .collect();
            (model, rows)
        })
        .collect()
}

/// Whether any model had an episode standing at its push (so a recovery rate exists).
pub fn any_pushed(push: &BTreeMap<String, Vec<PushSummaryRow>>) -> bool {
    push.values().flatten().any(|r| r.pushed > 0)
}

/// One model's representation metrics over its seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RepresentationSummary {
    /// Ridge probe R² per factor target.
    pub ridge_r2: BTreeMap<String, SeedStats>,
    /// MLP probe R² per factor target.
    pub mlp_r2: BTreeMap<String, SeedStats>,
    /// MIG.
    pub mig: SeedStats,
    /// DCI disentanglement.
    pub dci_disentanglement: SeedStats,
    /// SAP.
    pub sap: SeedStats,
    /// Effective rank.
    pub effective_rank: SeedStats,
}

/// Per model, the representation metrics of its seeds' analysed representations (the targets
/// are those of the model's first seed).
pub fn representation_summary<'a>(
    runs: impl IntoIterator<Item = (&'a str, &'a RepresentationResult)>,
) -> BTreeMap<String, RepresentationSummary> {
    let mut by_model: BTreeMap<String, Vec<&crate::suite::Representation>> = BTreeMap::new();
    for (model, rep) in runs {
        if let Some(rep) = rep.analysed() {
            by_model.entry(model.to_string()).or_default().push(rep);
        }
    }
    let finite = spec::json::finite;
    by_model
        .into_iter()
        .map(|(model, reps)| {
            let col = |f: &dyn Fn(&crate::suite::Representation) -> Option<f64>| {
                SeedStats::of(&reps.iter().filter_map(|r| f(r)).collect::<Vec<_>>())
            };
            let names: Vec<String> = reps[0].targets.iter().map(|t| t.target.clone()).collect();
            let per_target = |f: fn(&crate::suite::TargetResult) -> f64| -> BTreeMap<String, SeedStats> {
                names
                    .iter()
                    .enumerate()
                    .map(|(k, name)| (name.clone(), col(&|r| r.targets.get(k).and_then(|t| finite(f(t))))))
                    .collect()
            };
            let summary = RepresentationSummary {
                ridge_r2: per_target(|t| t.ridge_r2),
                mlp_r2: per_target(|t| t.mlp_r2),
                mig: col(&|r| r.disentanglement.and_then(|d| finite(d.mig))),
                dci_disentanglement: col(&|r| r.disentanglement.and_then(|d| finite(d.dci_disentanglement))),
                sap: col(&|r| r.disentanglement.and_then(|d| finite(d.sap))),
                effective_rank: col(&|r| finite(r.geometry.effective_rank)),
            };
            (model, summary)
        })
        .collect()
}
