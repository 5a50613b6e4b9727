//! Statistics for comparing runs: mean ± sd, t-intervals, percentile bootstrap intervals, paired
//! t-tests matched by seed id (a missing partner is an error, never a silent re-pairing) with
//! Cohen's d_z, Welch's t-test, Holm–Bonferroni over a declared family, and the 2×2 factorial
//! (bottleneck × aux loss) paired by seed.
//!
//! The Student-t distribution is computed from the regularized incomplete beta function
//! (continued fraction, Lentz's method); reference values in the tests come from SciPy.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A statistics input error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    /// Too few values.
    #[error("{what}: {got} values, need at least {need}")]
    TooFew {
        /// What was being computed.
        what: &'static str,
        /// Values given.
        got: usize,
        /// Values needed.
        need: usize,
    },
    /// A seed present in one arm of a paired comparison is missing in the other.
    #[error("seed {seed} has no partner in `{missing_in}`")]
    Unpaired {
        /// The seed id.
        seed: u64,
        /// The arm lacking it.
        missing_in: String,
    },
    /// A seed appears twice in one arm.
    #[error("seed {seed} appears twice in `{arm}`")]
    DuplicateSeed {
        /// The seed id.
        seed: u64,
        /// The arm.
        arm: String,
    },
}

/// Arithmetic mean.
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample standard deviation (n − 1 in the denominator).
pub fn sd(x: &[f64]) -> f64 {
    let m = mean(x);
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() as f64 - 1.0)).sqrt()
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, n = 9; ~15 significant digits).
pub fn ln_gamma(x: f64) -> f64 {
    const G: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection.
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = G[0];
    let t = x + 7.5;
    for (i, g) in G.iter().enumerate().skip(1) {
        a += g / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Continued fraction of the incomplete beta function (modified Lentz).
fn beta_cf(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=300 {
        let m = m as f64;
        let m2 = 2.0 * m;
        let aa = m * (b - m) * x / ((qam + m2) * (a + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        h *= d * c;
        let aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2));
        d = 1.0 + aa * d;
        if d.abs() < TINY {
            d = TINY;
        }
        c = 1.0 + aa / c;
        if c.abs() < TINY {
            c = TINY;
        }
        d = 1.0 / d;
        let del = d * c;
        h *= del;
        if (del - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

/// The regularized incomplete beta function I_x(a, b).
pub fn inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_front.exp() * beta_cf(a, b, x) / a
    } else {
        1.0 - ln_front.exp() * beta_cf(b, a, 1.0 - x) / b
    }
}

/// CDF of Student's t with `df` degrees of freedom.
pub fn t_cdf(t: f64, df: f64) -> f64 {
    let tail = 0.5 * inc_beta(df / 2.0, 0.5, df / (df + t * t));
    if t > 0.0 { 1.0 - tail } else { tail }
}

/// Two-sided p-value of a t statistic.
pub fn t_two_sided_p(t: f64, df: f64) -> f64 {
    inc_beta(df / 2.0, 0.5, df / (df + t * t)).min(1.0)
}

/// The `p` quantile of Student's t (bisection on the CDF to 1e-12).
pub fn t_quantile(p: f64, df: f64) -> f64 {
    let (mut lo, mut hi) = (-1e4, 1e4);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if t_cdf(mid, df) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Mean, sd and a two-sided t confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Summary {
    /// Values.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub sd: f64,
    /// Interval low end.
    pub ci_low: f64,
    /// Interval high end.
    pub ci_high: f64,
}

/// Mean ± sd and the `level` (e.g. 0.95) t-interval of the mean.
pub fn summarize(x: &[f64], level: f64) -> Result<Summary, StatsError> {
    if x.len() < 2 {
        return Err(StatsError::TooFew {
            what: "t-interval",
            got: x.len(),
            need: 2,
        });
    }
    let (m, s, n) = (mean(x), sd(x), x.len() as f64);
    let half = t_quantile(0.5 + level / 2.0, n - 1.0) * s / n.sqrt();
    Ok(Summary {
        n: x.len(),
        mean: m,
        sd: s,
        ci_low: m - half,
        ci_high: m + half,
    })
}

/// Linear-interpolation quantile of sorted values (NumPy's default method).
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (i, frac) = (pos.floor() as usize, pos - pos.floor());
    if i + 1 < sorted.len() {
        sorted[i] * (1.0 - frac) + sorted[i + 1] * frac
    } else {
        sorted[i]
    }
}

/// Percentile bootstrap interval of the mean: `resamples` resamples drawn with `seed`.
pub fn bootstrap_mean_ci(x: &[f64], level: f64, resamples: usize, seed: u64) -> Result<(f64, f64), StatsError> {
    if x.len() < 2 {
        return Err(StatsError::TooFew {
            what: "bootstrap",
            got: x.len(),
            need: 2,
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..x.len()).map(|_| x[rng.random_range(0..x.len())]).sum::<f64>() / x.len() as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let a = (1.0 - level) / 2.0;
    Ok((quantile_sorted(&means, a), quantile_sorted(&means, 1.0 - a)))
}

/// A t-test result.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TTest {
    /// The t statistic.
    pub t: f64,
    /// Degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p: f64,
    /// Mean difference (first − second).
    pub mean_diff: f64,
    /// Effect size: Cohen's d_z for paired tests (mean / sd of differences), Cohen's d with the
    /// pooled sd for Welch's.
    pub effect: f64,
}

fn by_seed(arm: &str, values: &[(u64, f64)]) -> Result<BTreeMap<u64, f64>, StatsError> {
    let mut m = BTreeMap::new();
    for &(seed, v) in values {
        if m.insert(seed, v).is_some() {
            return Err(StatsError::DuplicateSeed {
                seed,
                arm: arm.to_string(),
            });
        }
    }
    Ok(m)
}

/// Differences `a − b` matched by seed; every seed must be in both arms.
pub fn paired_differences(a: (&str, &[(u64, f64)]), b: (&str, &[(u64, f64)])) -> Result<Vec<f64>, StatsError> {
    let (ma, mb) = (by_seed(a.0, a.1)?, by_seed(b.0, b.1)?);
    for seed in ma.keys() {
        if !mb.contains_key(seed) {
            return Err(StatsError::Unpaired {
                seed: *seed,
                missing_in: b.0.to_string(),
            });
        }
    }
    for seed in mb.keys() {
        if !ma.contains_key(seed) {
            return Err(StatsError::Unpaired {
                seed: *seed,
                missing_in: a.0.to_string(),
            });
        }
    }
    Ok(ma.iter().map(|(s, v)| v - mb[s]).collect())
}

/// One-sample t-test of `d` against 0 (the paired test on differences). When every difference
/// is exactly 0 (two policies with the same value at every seed, e.g. a fall rate of 0 for both)
/// the test reads "no difference", t = 0 and p = 1, not the undefined 0 / 0.
pub fn one_sample_t(d: &[f64]) -> Result<TTest, StatsError> {
    if d.len() < 2 {
        return Err(StatsError::TooFew {
            what: "t-test",
            got: d.len(),
            need: 2,
        });
    }
    let (m, s, n) = (mean(d), sd(d), d.len() as f64);
    if d.iter().all(|x| *x == 0.0) {
        return Ok(TTest {
            t: 0.0,
            df: n - 1.0,
            p: 1.0,
            mean_diff: 0.0,
            effect: 0.0,
        });
    }
    let t = m / (s / n.sqrt());
    Ok(TTest {
        t,
        df: n - 1.0,
        p: t_two_sided_p(t, n - 1.0),
        mean_diff: m,
        effect: m / s,
    })
}

/// Paired t-test of `a` vs `b`, matched by seed id.
pub fn paired_t(a: (&str, &[(u64, f64)]), b: (&str, &[(u64, f64)])) -> Result<TTest, StatsError> {
    one_sample_t(&paired_differences(a, b)?)
}

/// Welch's unequal-variance t-test of `a` vs `b`.
pub fn welch_t(a: &[f64], b: &[f64]) -> Result<TTest, StatsError> {
    if a.len() < 2 || b.len() < 2 {
        return Err(StatsError::TooFew {
            what: "Welch's t-test",
            got: a.len().min(b.len()),
            need: 2,
        });
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (sd(a).powi(2) / na, sd(b).powi(2) / nb);
    let diff = mean(a) - mean(b);
    let t = diff / (va + vb).sqrt();
    let df = (va + vb).powi(2) / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let pooled = (((na - 1.0) * sd(a).powi(2) + (nb - 1.0) * sd(b).powi(2)) / (na + nb - 2.0)).sqrt();
    Ok(TTest {
        t,
        df,
        p: t_two_sided_p(t, df),
        mean_diff: diff,
        effect: diff / pooled,
    })
}

/// Holm–Bonferroni adjusted p-values of a declared family, in the input order (monotone in the
/// sorted order, capped at 1).
pub fn holm(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| p[i].total_cmp(&p[j]));
    let mut adjusted = vec![0.0; m];
    let mut running = 0.0f64;
    for (rank, &i) in order.iter().enumerate() {
        running = running.max(((m - rank) as f64 * p[i]).min(1.0));
        adjusted[i] = running;
    }
    adjusted
}

/// The 2×2 factorial (bottleneck × aux loss) from four cells paired by seed:
/// `both` = DynaMITE, `bottleneck` = `no_aux`, `aux` = `aux_only`, `neither` = `no_latent`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Factorial {
    /// Main effect of the bottleneck: mean over seeds of ((both + bottleneck) − (aux + neither)) / 2.
    pub bottleneck: TTest,
    /// Main effect of the aux loss: ((both + aux) − (bottleneck + neither)) / 2.
    pub aux: TTest,
    /// Interaction: (both − bottleneck) − (aux − neither).
    pub interaction: TTest,
}

/// The factorial analysis; every seed must be present in all four cells.
pub fn factorial_2x2(
    both: &[(u64, f64)],
    bottleneck: &[(u64, f64)],
    aux: &[(u64, f64)],
    neither: &[(u64, f64)],
) -> Result<Factorial, StatsError> {
    let cells = [
        ("dynamite", both),
        ("no_aux", bottleneck),
        ("aux_only", aux),
        ("no_latent", neither),
    ];
    let maps: Vec<BTreeMap<u64, f64>> = cells.iter().map(|(n, v)| by_seed(n, v)).collect::<Result<_, _>>()?;
    for (i, (name_i, _)) in cells.iter().enumerate() {
        for (j, _) in cells.iter().enumerate() {
            if let Some(seed) = maps[j].keys().find(|s| !maps[i].contains_key(s)) {
                return Err(StatsError::Unpaired {
                    seed: *seed,
                    missing_in: name_i.to_string(),
                });
            }
        }
    }
    let seeds: Vec<u64> = maps[0].keys().copied().collect();
    let per_seed = |f: &dyn Fn(f64, f64, f64, f64) -> f64| -> Vec<f64> {
        seeds
            .iter()
            .map(|s| f(maps[0][s], maps[1][s], maps[2][s], maps[3][s]))
            .collect()
    };
    Ok(Factorial {
        bottleneck: one_sample_t(&per_seed(&|a, b, c, d| ((a + b) - (c + d)) / 2.0))?,
        aux: one_sample_t(&per_seed(&|a, b, c, d| ((a + c) - (b + d)) / 2.0))?,
        interaction: one_sample_t(&per_seed(&|a, b, c, d| (a - b) - (c - d)))?,
    })
}

#[cfg(test)]
mod tests {
    //! Reference values: SciPy 1.17.1 / NumPy 2.4.6 on the data below
    //! (`scipy.stats.ttest_rel(a, b)`, `ttest_ind(a, b, equal_var=False)`, `t.ppf`, `t.cdf`,
    //! `t.interval(0.95, 7, loc=mean(a), scale=sem(a))`), statsmodels 0.15.0 `multipletests(p,
    //! method="holm")` for Holm.
    use super::*;

    const A: [f64; 8] = [0.82, 0.91, 0.77, 0.88, 0.95, 0.79, 0.85, 0.90];
    const B: [f64; 8] = [0.75, 0.86, 0.80, 0.81, 0.89, 0.70, 0.83, 0.84];

    fn seeded(v: &[f64]) -> Vec<(u64, f64)> {
        v.iter().enumerate().map(|(i, x)| (i as u64 + 1, *x)).collect()
    }

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b}");
    }

    #[test]
    fn t_distribution_matches_scipy() {
        close(t_quantile(0.975, 7.0), 2.364_624_251_592_784, 1e-9);
        close(t_quantile(0.975, 2.5), 3.574_654_842_003_681_7, 1e-9);
        close(t_cdf(-1.3, 4.0), 0.131_725_798_235_612_06, 1e-12);
    }

    #[test]
    fn paired_t_and_cohens_dz_match_scipy() {
        let r = paired_t(("a", &seeded(&A)), ("b", &seeded(&B))).expect("paired");
        close(r.t, 3.668_811_386_696_028_4, 1e-10);
        close(r.p, 0.007_976_773_042_878_721, 1e-12);
        close(r.effect, 1.297_120_705_213_591_4, 1e-10);
        assert_eq!(r.df, 7.0);
    }

    #[test]
    fn identical_arms_give_no_difference_not_an_undefined_test() {
        let same = seeded(&[0.0, 0.0, 0.0]);
        let r = paired_t(("a", &same), ("b", &same)).expect("paired");
        assert_eq!((r.t, r.p, r.mean_diff, r.effect), (0.0, 1.0, 0.0, 0.0));
        // The same nonzero difference at every seed is not "no difference".
        let shifted = seeded(&[0.1, 0.1, 0.1]);
        let r = paired_t(("a", &shifted), ("b", &same)).expect("paired");
        assert!(r.p < 1e-9, "{r:?}");
    }

    #[test]
    fn pairing_is_by_seed_id_not_list_order() {
        let mut b = seeded(&B);
        b.reverse();
        let r = paired_t(("a", &seeded(&A)), ("b", &b)).expect("paired");
        close(r.t, 3.668_811_386_696_028_4, 1e-10);
        b.pop();
        let err = paired_t(("a", &seeded(&A)), ("b", &b)).expect_err("a missing run is an error");
        assert_eq!(
            err,
            StatsError::Unpaired {
                seed: 1,
                missing_in: "b".into()
            }
        );
    }

    #[test]
    fn welch_matches_scipy() {
        let r = welch_t(&A, &B).expect("welch");
        close(r.t, 1.580_359_752_022_562_3, 1e-10);
        close(r.p, 0.136_359_784_133_059_6, 1e-10);
        close(r.df, 13.991_831_950_434_06, 1e-9);
    }

    #[test]
    fn t_interval_matches_scipy() {
        let s = summarize(&A, 0.95).expect("summary");
        close(s.ci_low, 0.806_552_464_268_589_4, 1e-10);
        close(s.ci_high, 0.910_947_535_731_410_6, 1e-10);
    }

    #[test]
    fn holm_is_monotone_and_matches_statsmodels() {
        let adj = holm(&[0.01, 0.04, 0.03, 0.005, 0.2]);
        for (a, b) in adj.iter().zip([0.04, 0.09, 0.09, 0.025, 0.2]) {
            close(*a, b, 1e-12);
        }
    }

    #[test]
    fn bootstrap_interval_brackets_the_mean_and_is_seeded() {
        let (lo, hi) = bootstrap_mean_ci(&A, 0.95, 4000, 3).expect("ci");
        let m = mean(&A);
        assert!(lo < m && m < hi && hi - lo < 0.1);
        assert_eq!(bootstrap_mean_ci(&A, 0.95, 4000, 3).expect("ci"), (lo, hi));
    }

    #[test]
    fn factorial_effects_are_recovered() {
        // Cell means: bottleneck +0.1, aux +0.2, interaction +0.05, plus per-seed noise.
        let noise = [0.01, -0.02, 0.015, 0.0, -0.01, 0.02];
        let cell = |b: f64, a: f64, i: f64| -> Vec<(u64, f64)> {
            noise
                .iter()
                .enumerate()
                .map(|(s, n)| (s as u64, 1.0 + b + a + i + n * (1.0 + b)))
                .collect()
        };
        let f = factorial_2x2(
            &cell(0.1, 0.2, 0.05),
            &cell(0.1, 0.0, 0.0),
            &cell(0.0, 0.2, 0.0),
            &cell(0.0, 0.0, 0.0),
        )
        .expect("factorial");
        close(f.bottleneck.mean_diff, 0.1 + 0.025, 0.01);
        close(f.aux.mean_diff, 0.2 + 0.025, 0.01);
        close(f.interaction.mean_diff, 0.05, 0.01);
        let err = factorial_2x2(
            &cell(0.1, 0.2, 0.05),
            &cell(0.1, 0.0, 0.0)[1..],
            &cell(0.0, 0.2, 0.0),
            &cell(0.0, 0.0, 0.0),
        )
        .expect_err("missing seed");
        assert!(matches!(err, StatsError::Unpaired { seed: 0, .. }), "{err:?}");
    }
}
