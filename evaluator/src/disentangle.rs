//! Disentanglement metrics between a learned code `z` (`n × d`, row-major) and the ground-truth
//! factors `v` (`n × m`, row-major), with the definitions compared by Locatello et al. (2019):
//! the mutual information gap ([`mig`]), DCI disentanglement, completeness and informativeness
//! ([`dci`], Eastwood & Williams 2018, with ridge regressors) and the SAP score ([`sap`]).
//!
//! Two choices are deliberate and must stay. MIG takes its mutual informations *and* its factor
//! entropies from one and the same discretization (dividing a continuous MI estimate by the
//! entropy of a discretized factor gives a ratio that is a fraction of nothing). DCI
//! informativeness and the SAP scores are measured on a held-out split, never on the samples the
//! regressors were fitted on.

use std::collections::BTreeMap;

use crate::probe::{Ridge, r2};

/// Equal-width bin index of every value: `bins` bins of equal width spanning the sample's
/// `min..=max` (the maximum goes into the last bin). A constant sample is all bin 0. Values must
/// be finite.
pub fn discretize(x: &[f64], bins: usize) -> Vec<usize> {
    let bins = bins.max(1);
    let lo = x.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let width = hi - lo;
    if width.is_nan() || width <= 0.0 {
        return vec![0; x.len()];
    }
    x.iter()
        .map(|v| (((v - lo) / width * bins as f64) as usize).min(bins - 1))
        .collect()
}

/// How often each key occurs, in key order: the sums over these counts then run in one order on
/// every run (a hash map's order changes from run to run, and with it the last bits of a sum).
fn counts<K: Ord>(keys: impl Iterator<Item = K>) -> BTreeMap<K, usize> {
    let mut c = BTreeMap::new();
    for k in keys {
        *c.entry(k).or_insert(0) += 1;
    }
    c
}

/// Plug-in (maximum-likelihood) entropy of a discrete sample, in nats.
pub fn discrete_entropy(a: &[usize]) -> f64 {
    let n = a.len() as f64;
    counts(a.iter().copied())
        .values()
        .map(|&c| {
            let p = c as f64 / n;
            -p * p.ln()
        })
        .sum()
}

/// Plug-in mutual information between two discrete samples of equal length, in nats:
/// Σ p(a, b) ln(p(a, b) / (p(a) p(b))) over the empirical joint distribution.
///
/// # Panics
/// If the samples differ in length.
pub fn discrete_mi(a: &[usize], b: &[usize]) -> f64 {
    assert_eq!(a.len(), b.len(), "discrete_mi: samples of different lengths");
    let n = a.len() as f64;
    let (ca, cb) = (counts(a.iter().copied()), counts(b.iter().copied()));
    let joint = counts(a.iter().copied().zip(b.iter().copied()));
    let mi: f64 = joint
        .iter()
        .map(|(&(x, y), &c)| {
            let pxy = c as f64 / n;
            pxy * (c as f64 * n / (ca[&x] as f64 * cb[&y] as f64)).ln()
        })
        .sum();
    mi.max(0.0)
}

/// Column `j` of a row-major matrix with `width` columns.
fn column(x: &[f64], width: usize, j: usize) -> Vec<f64> {
    x.iter().skip(j).step_by(width).copied().collect()
}

/// Number of rows of a row-major `x` with `width` columns, checking that it is whole.
fn rows_of(x: &[f64], width: usize, what: &str) -> usize {
    assert!(width > 0, "{what}: zero columns");
    assert_eq!(
        x.len() % width,
        0,
        "{what}: length {} is not a multiple of {width}",
        x.len()
    );
    x.len() / width
}

/// The largest and second largest of `s` (the second is 0 when `s` has one element).
fn top_two(s: impl Iterator<Item = f64>) -> (f64, f64) {
    s.fold((f64::NEG_INFINITY, 0.0f64), |(a, b), x| {
        if x > a { (x, a.max(b)) } else { (a, b.max(x)) }
    })
}

/// Mean of the defined entries (NaN if none is).
fn mean_defined(x: &[Option<f64>]) -> f64 {
    let defined: Vec<f64> = x.iter().flatten().copied().collect();
    if defined.is_empty() {
        f64::NAN
    } else {
        defined.iter().sum::<f64>() / defined.len() as f64
    }
}

/// The mutual information gap with its per-factor terms.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Mig {
    /// MIG: the mean of the defined per-factor gaps (NaN if none is defined).
    pub score: f64,
    /// Per factor k: (largest − second largest over j of I(z_j; v_k)) / H(v_k); `None` where
    /// the discretized factor is constant (H(v_k) = 0), which leaves it out of the mean.
    pub gaps: Vec<Option<f64>>,
    /// Per factor: H(v_k) of the discretized factor, in nats.
    pub entropies: Vec<f64>,
}

/// The mutual information gap of code `z` (`n × d`) for factors `v` (`n × m`), with
/// every code dimension and every factor discretized the same way, by [`discretize`] into
/// `bins` equal-width bins over its own min..max; I(z_j; v_k) and H(v_k) are plug-in estimates
/// from these discretizations. See [`mig_per_factor`] for the per-factor terms.
///
/// # Panics
/// If the shapes disagree.
pub fn mig(z: &[f64], d: usize, v: &[f64], m: usize, bins: usize) -> f64 {
    mig_per_factor(z, d, v, m, bins).score
}

/// [`mig`] with its per-factor gaps and factor entropies.
///
/// # Panics
/// If the shapes disagree.
pub fn mig_per_factor(z: &[f64], d: usize, v: &[f64], m: usize, bins: usize) -> Mig {
    let n = rows_of(z, d, "mig: z");
    assert_eq!(
        rows_of(v, m, "mig: v"),
        n,
        "mig: z and v have different numbers of rows"
    );
    let codes: Vec<Vec<usize>> = (0..d).map(|j| discretize(&column(z, d, j), bins)).collect();
    let mut gaps = Vec::with_capacity(m);
    let mut entropies = Vec::with_capacity(m);
    for k in 0..m {
        let factor = discretize(&column(v, m, k), bins);
        let h = discrete_entropy(&factor);
        entropies.push(h);
        if h > 0.0 {
            let (first, second) = top_two(codes.iter().map(|c| discrete_mi(c, &factor)));
            gaps.push(Some((first - second) / h));
        } else {
            gaps.push(None);
        }
    }
    Mig {
        score: mean_defined(&gaps),
        gaps,
        entropies,
    }
}

/// DCI scores with the importance matrix they come from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Dci {
    /// D = Σ_j ρ_j D_j, ρ_j = Σ_k R_jk / Σ_jk R_jk (NaN if R is all zero).
    pub disentanglement: f64,
    /// C: the unweighted mean of the defined C_k (NaN if none is).
    pub completeness: f64,
    /// Mean over the defined factors of the held-out R² of the factor's regressor.
    pub informativeness: f64,
    /// The importance matrix R, `d × m` row-major: |standardized ridge weight| of code dimension
    /// j in the regressor of factor k.
    pub importance: Vec<f64>,
    /// D_j = 1 − H_m(P_j·) per code dimension; `None` where its row of R is zero.
    pub per_code: Vec<Option<f64>>,
    /// C_k = 1 − H_d(P̃_·k) per factor; `None` where its column of R is zero (a factor constant
    /// on the training split).
    pub per_factor: Vec<Option<f64>>,
    /// Held-out R² per factor; `None` where the factor is constant on the test split.
    pub r2: Vec<Option<f64>>,
}

/// 1 − (entropy of the distribution proportional to `w`, in base `base`); `None` if `w` sums to
/// zero, 1 if `base` < 2 (a single outcome is trivially concentrated).
fn one_minus_entropy(w: &[f64], base: usize) -> Option<f64> {
    let total: f64 = w.iter().sum();
    if total.is_nan() || total <= 0.0 {
        return None;
    }
    if base < 2 {
        return Some(1.0);
    }
    Some(1.0 - entropy_of_weights(w)? / (base as f64).ln())
}

/// Entropy (nats) of non-negative weights normalized to a distribution; `None` if they sum to
/// zero or NaN.
pub fn entropy_of_weights(w: &[f64]) -> Option<f64> {
    let total: f64 = w.iter().sum();
    if total.is_nan() || total <= 0.0 {
        return None;
    }
    Some(
        w.iter()
            .filter(|&&x| x > 0.0)
            .map(|&x| {
                let p = x / total;
                -p * p.ln()
            })
            .sum(),
    )
}

/// Population standard deviation.
fn pop_sd(x: &[f64]) -> f64 {
    let mean = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / x.len() as f64).sqrt()
}

/// Held-out R², `None` where it is undefined (a constant target).
fn defined(r: f64) -> Option<f64> {
    r.is_finite().then_some(r)
}

/// DCI of code `z` for factors `v`: one [`Ridge`] regressor (penalty `alpha`; 1.0 is a sensible
/// default) per factor from the whole code, fitted on the training split (`z_train` `n × d`,
/// `v_train` `n × m`) and scored on the test split (`z_test`, `v_test`, same widths).
///
/// The importance R_jk is the absolute *standardized* weight: inputs standardized (as [`Ridge`]
/// does) and the weight divided by the factor's training standard deviation, so that R does not
/// depend on the units of either. Disentanglement: P_jk = R_jk / Σ_k R_jk, D_j = 1 − H_m(P_j·)
/// (entropy in base m), D = Σ_j ρ_j D_j with ρ_j = Σ_k R_jk / Σ_jk R_jk. Completeness:
/// P̃_jk = R_jk / Σ_j R_jk, C_k = 1 − H_d(P̃_·k) (base d), C = mean over factors (unweighted).
/// Informativeness: mean over factors of the test-split R².
///
/// # Panics
/// If the shapes disagree.
pub fn dci(z_train: &[f64], z_test: &[f64], d: usize, v_train: &[f64], v_test: &[f64], m: usize, alpha: f64) -> Dci {
    let n_train = rows_of(z_train, d, "dci: z_train");
    let n_test = rows_of(z_test, d, "dci: z_test");
    assert_eq!(rows_of(v_train, m, "dci: v_train"), n_train, "dci: train rows differ");
    assert_eq!(rows_of(v_test, m, "dci: v_test"), n_test, "dci: test rows differ");
    let mut importance = vec![0.0; d * m];
    let mut scores = Vec::with_capacity(m);
    for k in 0..m {
        let (y_train, y_test) = (column(v_train, m, k), column(v_test, m, k));
        let sd = pop_sd(&y_train);
        let model = Ridge::fit(z_train, d, &y_train, alpha);
        if sd > 0.0 {
            for (j, w) in model.importances().into_iter().enumerate() {
                importance[j * m + k] = w / sd;
            }
        }
        scores.push(defined(r2(&y_test, &model.predict(z_test))));
    }
    let row = |j: usize| &importance[j * m..(j + 1) * m];
    let per_code: Vec<Option<f64>> = (0..d).map(|j| one_minus_entropy(row(j), m)).collect();
    let per_factor: Vec<Option<f64>> = (0..m)
        .map(|k| one_minus_entropy(&column(&importance, m, k), d))
        .collect();
    let total: f64 = importance.iter().sum();
    let disentanglement = if total > 0.0 {
        (0..d)
            .filter_map(|j| per_code[j].map(|dj| dj * row(j).iter().sum::<f64>() / total))
            .sum()
    } else {
        f64::NAN
    };
    Dci {
        disentanglement,
        completeness: mean_defined(&per_factor),
        informativeness: mean_defined(&scores),
        importance,
        per_code,
        per_factor,
        r2: scores,
    }
}

/// The SAP score with its per-factor gaps and score matrix.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Sap {
    /// SAP: the mean of the defined per-factor gaps (NaN if none is defined).
    pub score: f64,
    /// Per factor: largest − second largest S_jk over code dimensions j; `None` where the factor
    /// is constant on the test split.
    pub gaps: Vec<Option<f64>>,
    /// The score matrix S, `d × m` row-major (NaN where the factor is constant on the test split).
    pub scores: Vec<f64>,
}

/// Penalty of SAP's one-dimensional regressions: practically ordinary least squares.
const SAP_ALPHA: f64 = 1e-6;

/// The SAP score of code `z` for factors `v`: S_jk is the test-split R² of a one-dimensional
/// linear regression of v_k on z_j fitted on the training split (`z_train` `n × d`, `v_train`
/// `n × m`; `z_test`, `v_test` the same widths), floored at 0 (a held-out R² below 0 means no
/// linear information; the in-sample squared correlation of the original is never negative);
/// per factor the gap between the two largest S_jk (the second counts as 0 when d = 1); SAP is
/// the mean gap over factors. See [`sap_per_factor`] for the parts.
///
/// # Panics
/// If the shapes disagree.
pub fn sap(z_train: &[f64], z_test: &[f64], d: usize, v_train: &[f64], v_test: &[f64], m: usize) -> f64 {
    sap_per_factor(z_train, z_test, d, v_train, v_test, m).score
}

/// [`sap`] with its per-factor gaps and score matrix.
///
/// # Panics
/// If the shapes disagree.
pub fn sap_per_factor(z_train: &[f64], z_test: &[f64], d: usize, v_train: &[f64], v_test: &[f64], m: usize) -> Sap {
    let n_train = rows_of(z_train, d, "sap: z_train");
    let n_test = rows_of(z_test, d, "sap: z_test");
    assert_eq!(rows_of(v_train, m, "sap: v_train"), n_train, "sap: train rows differ");
    assert_eq!(rows_of(v_test, m, "sap: v_test"), n_test, "sap: test rows differ");
    let mut scores = vec![0.0; d * m];
    for j in 0..d {
        let (x_train, x_test) = (column(z_train, d, j), column(z_test, d, j));
        for k in 0..m {
            let model = Ridge::fit(&x_train, 1, &column(v_train, m, k), SAP_ALPHA);
            let r = r2(&column(v_test, m, k), &model.predict(&x_test));
            scores[j * m + k] = if r.is_finite() { r.max(0.0) } else { f64::NAN };
        }
    }
    let gaps: Vec<Option<f64>> = (0..m)
        .map(|k| {
            let col = column(&scores, m, k);
            if col.iter().all(|s| s.is_finite()) {
                let (first, second) = top_two(col.into_iter());
                Some(first - second)
            } else {
                None
            }
        })
        .collect();
    Sap {
        score: mean_defined(&gaps),
        gaps,
        scores,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// `n × m` independent factors, uniform on [−1, 1].
    fn factors(n: usize, m: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..n * m).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// `x` (`n × a`) times the `a × b` row-major matrix `q`.
    fn matmul(x: &[f64], a: usize, q: &[f64], b: usize) -> Vec<f64> {
        x.chunks_exact(a)
            .flat_map(|row| (0..b).map(move |c| (0..a).map(|i| row[i] * q[i * b + c]).sum::<f64>()))
            .collect()
    }

    /// A disentangled code: z_j = 2 v_{π(j)} + N(0, 0.01²), with π = (2, 0, 1).
    fn disentangled(v: &[f64], rng: &mut ChaCha8Rng) -> Vec<f64> {
        const PERM: [usize; 3] = [2, 0, 1];
        v.chunks_exact(3)
            .flat_map(|row| PERM.map(|p| row[p]))
            .map(|x| {
                let e: f64 = StandardNormal.sample(rng);
                2.0 * x + 0.01 * e
            })
            .collect()
    }

    /// The 4 × 4 orthogonal Hadamard matrix H / 2: every code dimension mixes every factor with
    /// weight ±1/2.
    const HADAMARD: [f64; 16] = [
        0.5, 0.5, 0.5, 0.5, //
        0.5, -0.5, 0.5, -0.5, //
        0.5, 0.5, -0.5, -0.5, //
        0.5, -0.5, -0.5, 0.5,
    ];

    /// The entropy and MI sums run in one order, so a figure is the same to the last bit on every
    /// call and every run (the suite's outputs are reproducible byte for byte).
    #[test]
    fn discrete_figures_are_bit_identical_across_calls() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let a: Vec<usize> = (0..2000).map(|_| rng.random_range(0..20)).collect();
        let b: Vec<usize> = a.iter().map(|&x| (x + rng.random_range(0..6)) % 20).collect();
        let (mi, h) = (discrete_mi(&a, &b), discrete_entropy(&a));
        for _ in 0..50 {
            assert_eq!(discrete_mi(&a, &b).to_bits(), mi.to_bits());
            assert_eq!(discrete_entropy(&a).to_bits(), h.to_bits());
        }
    }

    #[test]
    fn discrete_helpers_on_hand_worked_cases() {
        assert_eq!(discretize(&[0.0, 0.49, 0.5, 1.0], 2), vec![0, 0, 1, 1]);
        assert_eq!(discretize(&[-3.0, 1.0, 5.0], 4), vec![0, 2, 3]);
        assert_eq!(discretize(&[7.0; 5], 10), vec![0; 5]);
        let (a, b) = ([0, 0, 1, 1], [0, 1, 0, 1]);
        assert!((discrete_entropy(&a) - 2f64.ln()).abs() < 1e-12);
        assert_eq!(discrete_entropy(&[3, 3, 3]), 0.0);
        assert!((discrete_mi(&a, &a) - 2f64.ln()).abs() < 1e-12);
        assert!(discrete_mi(&a, &b).abs() < 1e-12, "independent by construction");
        // I(a; a + 2b) = H(a) for a, b independent fair bits.
        let c = [0, 2, 1, 3];
        assert!((discrete_mi(&a, &c) - 2f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn a_disentangled_code_scores_high_on_every_metric() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = 5000;
        let (v_train, v_test) = (factors(n, 3, &mut rng), factors(n, 3, &mut rng));
        let (z_train, z_test) = (disentangled(&v_train, &mut rng), disentangled(&v_test, &mut rng));

        let mig = mig_per_factor(&z_test, 3, &v_test, 3, 20);
        assert!(mig.score > 0.8, "MIG {mig:?}");
        assert!(mig.gaps.iter().all(|g| g.is_some_and(|g| g > 0.75)), "MIG {mig:?}");

        let dci = dci(&z_train, &z_test, 3, &v_train, &v_test, 3, 1.0);
        assert!(dci.disentanglement > 0.95, "{dci:?}");
        assert!(dci.completeness > 0.95, "{dci:?}");
        assert!(dci.informativeness > 0.99, "{dci:?}");

        let sap = sap(&z_train, &z_test, 3, &v_train, &v_test, 3);
        assert!(sap > 0.95, "SAP {sap}");
    }

    #[test]
    fn a_monotone_nonlinear_code_keeps_a_high_mig() {
        // z_j = tanh(2 v_j) + noise: the information is all there, but equal-width bins on z are
        // not equal-width on v, so MIG is lower than for a linear code.
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let n = 5000;
        let v = factors(n, 3, &mut rng);
        let z: Vec<f64> = v
            .iter()
            .map(|x| {
                let e: f64 = StandardNormal.sample(&mut rng);
                (2.0 * x).tanh() + 0.005 * e
            })
            .collect();
        let mig = mig(&z, 3, &v, 3, 20);
        assert!(mig > 0.6, "MIG {mig}");
    }

    #[test]
    fn an_entangled_code_holds_the_information_but_scores_low() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let n = 5000;
        let (v_train, v_test) = (factors(n, 4, &mut rng), factors(n, 4, &mut rng));
        let (z_train, z_test) = (matmul(&v_train, 4, &HADAMARD, 4), matmul(&v_test, 4, &HADAMARD, 4));

        let mig = mig(&z_test, 4, &v_test, 4, 20);
        assert!(mig < 0.1, "MIG {mig}");

        let dci = dci(&z_train, &z_test, 4, &v_train, &v_test, 4, 1.0);
        assert!(dci.disentanglement < 0.1, "{dci:?}");
        assert!(dci.completeness < 0.1, "{dci:?}");
        assert!(dci.informativeness > 0.99, "{dci:?}");

        let sap = sap(&z_train, &z_test, 4, &v_train, &v_test, 4);
        assert!(sap < 0.1, "SAP {sap}");
    }

    #[test]
    fn a_code_independent_of_the_factors_is_uninformative() {
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let n = 5000;
        let (v_train, v_test) = (factors(n, 3, &mut rng), factors(n, 3, &mut rng));
        let mut noise = |len: usize| -> Vec<f64> { (0..len).map(|_| StandardNormal.sample(&mut rng)).collect() };
        let (z_train, z_test) = (noise(n * 5), noise(n * 5));

        let dci = dci(&z_train, &z_test, 5, &v_train, &v_test, 3, 1.0);
        assert!(dci.informativeness.abs() < 0.01, "{dci:?}");
        let sap = sap(&z_train, &z_test, 5, &v_train, &v_test, 3);
        assert!(sap < 0.01, "SAP {sap}");
        let mig = mig(&z_test, 5, &v_test, 3, 20);
        assert!(mig < 0.02, "MIG {mig}");
    }

    #[test]
    fn dci_does_not_depend_on_the_units_of_code_or_factors() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        let n = 2000;
        let (v_train, v_test) = (factors(n, 3, &mut rng), factors(n, 3, &mut rng));
        // A partly entangled code, so that the scores are not at their extremes.
        let q = [1.0, 0.5, 0.0, 0.0, 1.0, 0.3, 0.2, 0.0, 1.0];
        let (z_train, z_test) = (matmul(&v_train, 3, &q, 3), matmul(&v_test, 3, &q, 3));
        let base = dci(&z_train, &z_test, 3, &v_train, &v_test, 3, 1e-6);
        let units = [1000.0, 0.001, 7.0];
        let rescale = |x: &[f64]| -> Vec<f64> { x.iter().enumerate().map(|(i, x)| x * units[i % 3]).collect() };
        let scaled = dci(
            &rescale(&z_train),
            &rescale(&z_test),
            3,
            &rescale(&v_train),
            &rescale(&v_test),
            3,
            1e-6,
        );
        for (a, b) in [
            (base.disentanglement, scaled.disentanglement),
            (base.completeness, scaled.completeness),
            (base.informativeness, scaled.informativeness),
        ] {
            assert!((a - b).abs() < 1e-6, "{base:?} vs {scaled:?}");
        }
        assert!(base.disentanglement > 0.2 && base.disentanglement < 0.9, "{base:?}");
    }

    #[test]
    fn constant_factors_are_left_out() {
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let n = 1000;
        // Factor 1 is constant; z copies factor 0.
        let v: Vec<f64> = (0..n).flat_map(|_| [rng.random_range(-1.0..1.0), 4.0]).collect();
        let z: Vec<f64> = v
            .chunks_exact(2)
            .flat_map(|r| [r[0], rng.random_range(-1.0..1.0)])
            .collect();
        let mig = mig_per_factor(&z, 2, &v, 2, 10);
        assert_eq!(mig.gaps[1], None);
        assert!(mig.gaps[0].is_some_and(|g| g > 0.9), "{mig:?}");
        assert!((mig.score - mig.gaps[0].expect("defined")).abs() < 1e-12);
        let dci = dci(&z, &z, 2, &v, &v, 2, 1.0);
        assert_eq!(dci.per_factor[1], None);
        assert_eq!(dci.r2[1], None);
        assert!(dci.completeness > 0.95 && dci.informativeness > 0.99, "{dci:?}");
        let sap = sap_per_factor(&z, &z, 2, &v, &v, 2);
        assert_eq!(sap.gaps[1], None);
        assert!(sap.score > 0.95, "{sap:?}");
    }
}
