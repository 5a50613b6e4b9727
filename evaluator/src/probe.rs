//! Linear probes: how much of each factor a representation holds linearly. Ridge regression
//! with its penalty chosen by inner cross-validation, evaluated by K-fold cross-validation
//! **grouped by episode** (samples of one episode are strongly correlated, so an episode never
//! contributes to both the training and the test side of a fold), scored as pooled
//! out-of-fold R², with predictions clipped to the training side's factor range.

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};
use rand::SeedableRng;
use rand::seq::SliceRandom;

/// Fold index of every sample: the distinct groups, shuffled with `seed`, dealt round-robin
/// into `k` folds.
pub fn grouped_folds(groups: &[u64], k: usize, seed: u64) -> Vec<usize> {
    let mut distinct: Vec<u64> = groups.to_vec();
    distinct.sort_unstable();
    distinct.dedup();
    distinct.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    let fold_of: std::collections::HashMap<u64, usize> =
        distinct.iter().enumerate().map(|(i, g)| (*g, i % k.max(1))).collect();
    groups.iter().map(|g| fold_of[g]).collect()
}

/// A fitted ridge model: standardized features internally, intercept light_penalty.
#[derive(Debug, Clone)]
pub struct Ridge {
    mean: Vec<f64>,
    scale: Vec<f64>,
    weights: DVector<f64>,
    intercept: f64,
}

impl Ridge {
    /// Fits `y ≈ x w + b` on the rows of `x` (`n × d`) with penalty `alpha`.
    pub fn fit(x: &[f64], d: usize, y: &[f64], alpha: f64) -> Ridge {
        let design = RidgeDesign::new(x, d, (0..y.len()).collect(), &[alpha]);
        design.solve(&design.moments(x, y), 0)
    }

    /// Predictions for the rows of `x`.
    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        let w = self.raw_weights();
        x.chunks_exact(w.len()).map(|row| self.predict_row(&w, row)).collect()
    }

    /// The weights on the centred, unscaled features (`w_j / scale_j`).
    fn raw_weights(&self) -> Vec<f64> {
        self.weights.iter().zip(&self.scale).map(|(w, s)| w / s).collect()
    }

    fn predict_row(&self, raw_weights: &[f64], row: &[f64]) -> f64 {
        self.intercept
            + row
                .iter()
                .zip(&self.mean)
                .zip(raw_weights)
                .map(|((v, m), w)| (v - m) * w)
                .sum::<f64>()
    }

    /// Absolute standardized weights (feature importances for DCI-style analyses).
    pub fn importances(&self) -> Vec<f64> {
        self.weights.iter().map(|w| w.abs()).collect()
    }
}

/// One set of training rows of a code `x` (`n × d`), standardized, with its Gram matrix factorized
/// for each of a list of penalties. It depends on the code and the rows, never on the factor, so
/// a probe builds it once per fold and fits every target and permutation null with it: the
/// Gram matrix (`rows × d²`) is the fit's whole cost, the rest is `rows × d`.
struct RidgeDesign {
    rows: Vec<usize>,
    mean: Vec<f64>,
    scale: Vec<f64>,
    /// The Cholesky factor of `XᵀX + αI` per penalty; `None` where it is not positive definite
    /// (the fit is then all-zero weights: the training mean).
    factors: Vec<Option<Cholesky<f64, Dyn>>>,
}

impl RidgeDesign {
    fn new(x: &[f64], d: usize, rows: Vec<usize>, alphas: &[f64]) -> RidgeDesign {
        let n = rows.len() as f64;
        let mean: Vec<f64> = (0..d)
            .map(|j| rows.iter().map(|&i| x[i * d + j]).sum::<f64>() / n)
            .collect();
        let scale: Vec<f64> = (0..d)
            .map(|j| {
                let v = rows.iter().map(|&i| (x[i * d + j] - mean[j]).powi(2)).sum::<f64>() / n;
                if v > 1e-24 { v.sqrt() } else { 1.0 }
            })
            .collect();
        let xs = DMatrix::from_fn(rows.len(), d, |r, j| (x[rows[r] * d + j] - mean[j]) / scale[j]);
        let gram = xs.tr_mul(&xs);
        let factors = alphas
            .iter()
            .map(|&alpha| (&gram + DMatrix::identity(d, d) * alpha).cholesky())
            .collect();
        RidgeDesign {
            rows,
            mean,
            scale,
            factors,
        }
    }

    /// What a fit to `y` (indexed like the rows of `x`) needs beside the penalty: `y`'s mean on
    /// the rows and `Xᵀ(y - ȳ)` on the standardized features (the `rows × d` part of a fit,
    /// the same for every penalty).
    fn moments(&self, x: &[f64], y: &[f64]) -> (f64, DVector<f64>) {
        let d = self.mean.len();
        let y_mean = self.rows.iter().map(|&i| y[i]).sum::<f64>() / self.rows.len() as f64;
        // The centred sums, scaled once at the end.
        let mut sums = vec![0.0; d];
        for &i in &self.rows {
            let yc = y[i] - y_mean;
            for ((acc, v), m) in sums.iter_mut().zip(&x[i * d..(i + 1) * d]).zip(&self.mean) {
                *acc += (v - m) * yc;
            }
        }
        let rhs = DVector::from_iterator(d, sums.iter().zip(&self.scale).map(|(acc, s)| acc / s));
        (y_mean, rhs)
    }

    /// The fit with the `alpha`-th penalty, from [`RidgeDesign::moments`] of its target.
    fn solve(&self, (y_mean, rhs): &(f64, DVector<f64>), alpha: usize) -> Ridge {
        let weights = self.factors[alpha]
            .as_ref()
            .map_or_else(|| DVector::zeros(self.mean.len()), |c| c.solve(rhs));
        Ridge {
            mean: self.mean.clone(),
            scale: self.scale.clone(),
            weights,
            intercept: *y_mean,
        }
    }

    /// `y` on the training rows.
    fn targets(&self, y: &[f64]) -> Vec<f64> {
        self.rows.iter().map(|&i| y[i]).collect()
    }
}

/// R² of predictions.
pub fn r2(y: &[f64], pred: &[f64]) -> f64 {
    let m = y.iter().sum::<f64>() / y.len() as f64;
    let ss_tot: f64 = y.iter().map(|v| (v - m).powi(2)).sum();
    let ss_res: f64 = y.iter().zip(pred).map(|(a, b)| (a - b).powi(2)).sum();
    if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { f64::NAN }
}

/// The model's predictions for the rows `idx` of `x`, clipped to the range of `y_train`. The
/// factors are bounded (the sim's factor contract), so a prediction beyond every training value
/// is an extrapolation the probe has no evidence for. Without the clip, one held-out episode
/// whose latent lay up to 8 sd outside the training episodes decided a pooled R² on its own
/// (-1.4, where the probe without that episode's predictions gave 0.24).
fn predict_within_range(model: &Ridge, x: &[f64], d: usize, idx: &[usize], y_train: &[f64]) -> Vec<f64> {
    let lo = y_train.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = y_train.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let w = model.raw_weights();
    idx.iter()
        .map(|&i| model.predict_row(&w, &x[i * d..(i + 1) * d]).clamp(lo, hi))
        .collect()
}

/// The penalties tried by the inner cross-validation.
/// On standardized features the Gram matrix's diagonal is the sample count, so the largest
/// penalties (up to 1e6, far above the ~1e4 samples a representation suite collects) shrink the
/// probe to the training mean: when the code holds nothing about a factor, the inner CV can pick
/// "predict the mean" and the out-of-fold R² stays near 0 instead of far below it.
pub const ALPHAS: [f64; 10] = [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5, 1e6];

/// Pooled out-of-fold R² of a ridge probe from `x` (`n × d`) to `y`, with `k` outer folds
/// grouped by `groups` (episode ids) and the penalty chosen per outer fold by a grouped inner
/// cross-validation on its training side; predictions are clipped to the training side's range
/// of `y`. Returns (R², the chosen alphas). [`RidgeProbe`] gives the same for many targets on
/// one code.
pub fn ridge_probe(x: &[f64], d: usize, y: &[f64], groups: &[u64], k: usize, seed: u64) -> (f64, Vec<f64>) {
    RidgeProbe::new(x, d, groups, k, seed).score(y)
}

/// [`ridge_probe`]'s folds on one code, with the designs of every outer and inner fold computed
/// once: scoring a target then costs `n × d` per fit instead of `n × d²` (the representation
/// suite probes each code for every factor and 19 permutation nulls of it).
pub struct RidgeProbe<'a> {
    x: &'a [f64],
    d: usize,
    n: usize,
    folds: Vec<OuterFold>,
}

/// An outer fold: its held-out rows, the design of its training side, and the inner folds that
/// choose its penalty (each a design and its held-out rows).
struct OuterFold {
    test: Vec<usize>,
    design: RidgeDesign,
    inner: Vec<(RidgeDesign, Vec<usize>)>,
}

/// Row indices of `folds` in fold `f` (or out of it), mapped through `index`.
fn split(folds: &[usize], f: usize, index: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for (local, &fold) in folds.iter().enumerate() {
        if fold == f { &mut test } else { &mut train }.push(index[local]);
    }
    (train, test)
}

impl<'a> RidgeProbe<'a> {
    /// The folds of a probe on code `x` (`n × d`) grouped by `groups`, as [`ridge_probe`] draws them.
    pub fn new(x: &'a [f64], d: usize, groups: &[u64], k: usize, seed: u64) -> RidgeProbe<'a> {
        let n = groups.len();
        let all: Vec<usize> = (0..n).collect();
        let outer = grouped_folds(groups, k, seed);
        let folds = (0..k)
            .filter_map(|f| {
                let (train, test) = split(&outer, f, &all);
                if test.is_empty() || train.is_empty() {
                    return None;
                }
                let inner_groups: Vec<u64> = train.iter().map(|&i| groups[i]).collect();
                let inner_k = k.clamp(2, 3);
                let inner_folds = grouped_folds(&inner_groups, inner_k, seed ^ (f as u64 + 1));
                let inner = (0..inner_k)
                    .map(|fi| split(&inner_folds, fi, &train))
                    .filter(|(tr, te)| !tr.is_empty() && !te.is_empty())
                    .map(|(tr, te)| (RidgeDesign::new(x, d, tr, &ALPHAS), te))
                    .collect();
                Some(OuterFold {
                    test,
                    design: RidgeDesign::new(x, d, train, &ALPHAS),
                    inner,
                })
            })
            .collect();
        RidgeProbe { x, d, n, folds }
    }

    /// (Pooled out-of-fold R² of `y`, the penalty chosen in each outer fold.)
    pub fn score(&self, y: &[f64]) -> (f64, Vec<f64>) {
        let mut pred = vec![0.0; self.n];
        let mut chosen = Vec::new();
        for fold in &self.folds {
            let alpha = self.best_alpha(fold, y);
            chosen.push(ALPHAS[alpha]);
            let model = fold.design.solve(&fold.design.moments(self.x, y), alpha);
            let y_train = fold.design.targets(y);
            for (&i, p) in fold
                .test
                .iter()
                .zip(predict_within_range(&model, self.x, self.d, &fold.test, &y_train))
            {
                pred[i] = p;
            }
        }
        (r2(y, &pred), chosen)
    }

    /// The index in [`ALPHAS`] of the penalty chosen by `fold`'s inner cross-validation, by the
    /// one-standard-error rule (Hastie, Tibshirani & Friedman, *The Elements of Statistical
    /// Learning*, §7.10): the largest penalty whose mean fold MSE is within one standard error of
    /// the best one. Picking the bare minimum is unstable when the scores are near-tied, as they
    /// are when the code holds little about the factor; on a collinear code (a collapsed latent)
    /// a near-zero penalty then fits the near-null directions and extrapolates wildly on the
    /// held-out episodes.
    fn best_alpha(&self, fold: &OuterFold, y: &[f64]) -> usize {
        // Per inner fold, its target's moments once, then the held-out MSE of every penalty.
        let mse_by_fold: Vec<Vec<f64>> = fold
            .inner
            .iter()
            .map(|(design, test)| {
                let y_train = design.targets(y);
                let moments = design.moments(self.x, y);
                (0..ALPHAS.len())
                    .map(|alpha| {
                        let model = design.solve(&moments, alpha);
                        let sse: f64 = test
                            .iter()
                            .zip(predict_within_range(&model, self.x, self.d, test, &y_train))
                            .map(|(&i, p)| (y[i] - p).powi(2))
                            .sum();
                        sse / test.len() as f64
                    })
                    .collect()
            })
            .collect();
        let fold_mse: Vec<Vec<f64>> = (0..ALPHAS.len())
            .map(|alpha| mse_by_fold.iter().map(|m| m[alpha]).collect())
            .collect();
        one_standard_error_index(&fold_mse)
    }
}

/// The index of the largest penalty whose mean of `fold_mse` is within one standard error (of
/// the best penalty's fold MSEs) of the best mean; `fold_mse[i]` holds the held-out MSEs of the
/// `i`-th penalty, penalties ascending. 0 when no penalty was scored.
pub fn one_standard_error_index(fold_mse: &[Vec<f64>]) -> usize {
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let Some(best) = (0..fold_mse.len())
        .filter(|&i| !fold_mse[i].is_empty())
        .min_by(|&a, &b| mean(&fold_mse[a]).total_cmp(&mean(&fold_mse[b])))
    else {
        return 0;
    };
    let folds = &fold_mse[best];
    let m = mean(folds);
    let se = if folds.len() > 1 {
        (folds.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (folds.len() - 1) as f64).sqrt()
            / (folds.len() as f64).sqrt()
    } else {
        0.0
    };
    (0..fold_mse.len())
        .rev()
        .find(|&i| !fold_mse[i].is_empty() && mean(&fold_mse[i]) <= m + se)
        .unwrap_or(best)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn rows(x: &[f64], d: usize, idx: &[usize]) -> Vec<f64> {
        idx.iter()
            .flat_map(|&i| x[i * d..(i + 1) * d].iter().copied())
            .collect()
    }

    #[test]
    fn grouped_folds_never_split_an_episode() {
        let groups: Vec<u64> = (0..500).map(|i| (i / 7) as u64).collect();
        let folds = grouped_folds(&groups, 5, 9);
        for g in 0..=(499 / 7) {
            let f: std::collections::BTreeSet<usize> = groups
                .iter()
                .zip(&folds)
                .filter(|(x, _)| **x == g as u64)
                .map(|(_, f)| *f)
                .collect();
            assert_eq!(f.len(), 1, "episode {g} in folds {f:?}");
        }
        let used: std::collections::BTreeSet<usize> = folds.iter().copied().collect();
        assert_eq!(used.len(), 5);
    }

    #[test]
    fn a_probe_recovers_a_known_r2() {
        // y = x·w + noise with Var(x·w) = 1 and Var(noise) = 1/3: population R² = 0.75.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (n, d) = (3000, 6);
        let w = [0.5, -0.5, 0.5, -0.5, 0.0, 0.0];
        let x: Vec<f64> = (0..n * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let y: Vec<f64> = (0..n)
            .map(|i| {
                let s: f64 = (0..d).map(|j| x[i * d + j] * w[j]).sum();
                let e: f64 = StandardNormal.sample(&mut rng);
                s + e * (1.0f64 / 3.0).sqrt()
            })
            .collect();
        let groups: Vec<u64> = (0..n).map(|i| (i / 20) as u64).collect();
        let (score, alphas) = ridge_probe(&x, d, &y, &groups, 5, 1);
        assert!((score - 0.75).abs() < 0.03, "R² {score}");
        assert_eq!(alphas.len(), 5);
        // A representation unrelated to y: R² near zero (slightly negative out of fold).
        let z: Vec<f64> = (0..n * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let (score, _) = ridge_probe(&z, d, &y, &groups, 5, 1);
        assert!(score.abs() < 0.03, "R² {score}");
    }

    /// A ridge fit by its textbook form on the standardized rows: `(XᵀX + αI) w = Xᵀ(y - ȳ)`.
    fn fit_from_scratch(x: &[f64], d: usize, y: &[f64], alpha: f64) -> Ridge {
        let n = y.len();
        let mean: Vec<f64> = (0..d)
            .map(|j| (0..n).map(|i| x[i * d + j]).sum::<f64>() / n as f64)
            .collect();
        let scale: Vec<f64> = (0..d)
            .map(|j| {
                let v = (0..n).map(|i| (x[i * d + j] - mean[j]).powi(2)).sum::<f64>() / n as f64;
                if v > 1e-24 { v.sqrt() } else { 1.0 }
            })
            .collect();
        let xs = DMatrix::from_fn(n, d, |i, j| (x[i * d + j] - mean[j]) / scale[j]);
        let y_mean = y.iter().sum::<f64>() / n as f64;
        let yc = DVector::from_iterator(n, y.iter().map(|v| v - y_mean));
        let gram = xs.transpose() * &xs + DMatrix::identity(d, d) * alpha;
        let weights = gram
            .cholesky()
            .expect("positive definite")
            .solve(&(xs.transpose() * yc));
        Ridge {
            mean,
            scale,
            weights,
            intercept: y_mean,
        }
    }

    /// The probe by its definition: every fold's and penalty's ridge fitted from scratch on a
    /// copy of its rows (the probe before its designs were shared).
    fn probe_from_scratch(x: &[f64], d: usize, y: &[f64], groups: &[u64], k: usize, seed: u64) -> (f64, Vec<f64>) {
        let fit_score = |train: &[usize], test: &[usize], alpha: f64| -> Vec<f64> {
            let yt: Vec<f64> = train.iter().map(|&i| y[i]).collect();
            let m = fit_from_scratch(&rows(x, d, train), d, &yt, alpha);
            predict_within_range(&m, x, d, test, &yt)
        };
        let folds = grouped_folds(groups, k, seed);
        let (mut pred, mut chosen) = (vec![0.0; y.len()], Vec::new());
        for f in 0..k {
            let train: Vec<usize> = (0..y.len()).filter(|&i| folds[i] != f).collect();
            let test: Vec<usize> = (0..y.len()).filter(|&i| folds[i] == f).collect();
            let gt: Vec<u64> = train.iter().map(|&i| groups[i]).collect();
            let inner = grouped_folds(&gt, 3, seed ^ (f as u64 + 1));
            let fold_mse: Vec<Vec<f64>> = ALPHAS
                .iter()
                .map(|&alpha| {
                    (0..3)
                        .map(|fi| {
                            let tr: Vec<usize> =
                                (0..train.len()).filter(|&j| inner[j] != fi).map(|j| train[j]).collect();
                            let te: Vec<usize> =
                                (0..train.len()).filter(|&j| inner[j] == fi).map(|j| train[j]).collect();
                            let p = fit_score(&tr, &te, alpha);
                            te.iter().zip(p).map(|(&i, p)| (y[i] - p).powi(2)).sum::<f64>() / te.len() as f64
                        })
                        .collect()
                })
                .collect();
            let alpha = ALPHAS[one_standard_error_index(&fold_mse)];
            chosen.push(alpha);
            for (&i, p) in test.iter().zip(fit_score(&train, &test, alpha)) {
                pred[i] = p;
            }
        }
        (r2(y, &pred), chosen)
    }

    #[test]
    fn a_probe_with_shared_designs_scores_as_one_fitted_from_scratch() {
        // A code that holds one factor partly and another not at all, probed for both and for
        // a shuffled copy: the same penalties and the same R² as fitting every fold anew.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let (episodes, per, d) = (60, 10, 5);
        let (mut x, mut groups, mut held, mut unrelated) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for e in 0..episodes {
            let (f, u): (f64, f64) = (rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            for _ in 0..per {
                for j in 0..d {
                    let noise: f64 = StandardNormal.sample(&mut rng);
                    x.push(if j == 0 { f + 0.7 * noise } else { noise });
                }
                groups.push(e as u64);
                held.push(f);
                unrelated.push(u);
            }
        }
        let mut shuffled = held.clone();
        shuffled.reverse();
        let probe = RidgeProbe::new(&x, d, &groups, 5, 3);
        for y in [&held, &unrelated, &shuffled] {
            let (shared, shared_alphas) = probe.score(y);
            let (scratch, scratch_alphas) = probe_from_scratch(&x, d, y, &groups, 5, 3);
            assert_eq!(shared_alphas, scratch_alphas);
            assert!((shared - scratch).abs() < 1e-9, "R² {shared} vs {scratch}");
        }
        assert!(probe.score(&held).0 > 0.3, "the held factor is found");
    }

    #[test]
    fn the_largest_penalty_within_one_standard_error_of_the_best_is_chosen() {
        // Penalties 0.1, 1, 10, 100. Best mean 1.0 at alpha 1 (folds 0.8, 1.0, 1.2: sd 0.2, SE 0.2/sqrt 3 = 0.1155).
        let fold_mse = vec![
            vec![1.0, 1.1, 1.2],   // mean 1.10: within 1 SE
            vec![0.8, 1.0, 1.2],   // mean 1.00: the best
            vec![1.05, 1.1, 1.15], // mean 1.10: within, and larger
            vec![1.1, 1.2, 1.3],   // mean 1.20: beyond 1.1155
        ];
        assert_eq!(one_standard_error_index(&fold_mse), 2, "alpha 10");
        // Zero spread: only the best itself qualifies.
        let exact = vec![vec![2.0, 2.0], vec![1.0, 1.0], vec![1.5, 1.5], vec![3.0, 3.0]];
        assert_eq!(one_standard_error_index(&exact), 1, "alpha 1");
        assert_eq!(one_standard_error_index(&[vec![], vec![]]), 0, "nothing scored");
    }

    #[test]
    fn one_episode_off_the_training_support_does_not_decide_the_score() {
        // Dimension 0 carries the factor, dimension 1 is noise. In one episode the code leaves
        // the training support (8 sd out, as a latent does in a fall unlike the others) while
        // its factor stays ordinary: a linear fit extrapolates far beyond every factor value.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let (episodes, per) = (60, 20);
        let (mut x, mut y, mut groups) = (Vec::new(), Vec::new(), Vec::new());
        for e in 0..episodes {
            let factor: f64 = rng.random_range(-1.0..1.0);
            let off = if e == 17 { 8.0 } else { 0.0 };
            for _ in 0..per {
                let (a, b): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
                x.extend([factor + 0.5 * a + off, b]);
                y.push(factor);
                groups.push(e as u64);
            }
        }
        // Population R² of the signal: Var(f) / (Var(f) + 0.25) = (1/3) / (1/3 + 1/4) = 0.571.
        // The episode still bends the fits that train on it (0.32 here); without the clip its
        // own held-out predictions take the score to -0.64.
        let (score, alphas) = ridge_probe(&x, 2, &y, &groups, 5, 2);
        assert!(score > 0.25 && score < 0.65, "R² {score}, alphas {alphas:?}");
    }

    #[test]
    fn a_code_of_episode_noise_is_shrunk_to_the_mean_not_overfitted() {
        // 100 episodes x 20 samples: the 24-d code is an episode-level random vector (plus a
        // little per-sample noise), the factor an independent per-episode value. With only ~80
        // training episodes, a lightly penalized fit matches the training episodes' factors
        // through the code and scores far below 0 out of fold (-0.22 at 1e3, the largest
        // penalty of an earlier grid); the inner CV must pick a penalty that shrinks it to the
        // mean (-0.02).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (episodes, per, d) = (100, 20, 24);
        let codes: Vec<f64> = (0..episodes * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let factors: Vec<f64> = (0..episodes).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut x = Vec::new();
        let (mut y, mut groups) = (Vec::new(), Vec::new());
        for e in 0..episodes {
            for _ in 0..per {
                for j in 0..d {
                    let noise: f64 = StandardNormal.sample(&mut rng);
                    x.push(codes[e * d + j] + 0.1 * noise);
                }
                y.push(factors[e]);
                groups.push(e as u64);
            }
        }
        let (score, alphas) = ridge_probe(&x, d, &y, &groups, 5, 3);
        let light_penalty = {
            let folds = grouped_folds(&groups, 5, 3);
            let mut pred = vec![0.0; y.len()];
            for f in 0..5 {
                let train: Vec<usize> = (0..y.len()).filter(|&i| folds[i] != f).collect();
                let test: Vec<usize> = (0..y.len()).filter(|&i| folds[i] == f).collect();
                let yt: Vec<f64> = train.iter().map(|&i| y[i]).collect();
                let m = Ridge::fit(&rows(&x, d, &train), d, &yt, 1e3);
                for (&i, p) in test.iter().zip(m.predict(&rows(&x, d, &test))) {
                    pred[i] = p;
                }
            }
            r2(&y, &pred)
        };
        assert!(
            light_penalty < -0.15,
            "the old grid's largest penalty: R² {light_penalty}"
        );
        assert!(score > -0.1 && score < 0.05, "R² {score}, alphas {alphas:?}");
        assert!(alphas.iter().all(|a| *a >= 1e4), "alphas {alphas:?}");
    }
}
