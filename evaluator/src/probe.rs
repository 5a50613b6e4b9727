//! Linear probes: how much of each factor a representation holds linearly. Ridge regression
//! with its penalty chosen by inner cross-validation, evaluated by K-fold cross-validation
//! **grouped by episode** (samples of one episode are strongly correlated, so an episode never
//! contributes to both the training and the test side of a fold), scored as pooled
//! out-of-fold R².

use nalgebra::{DMatrix, DVector};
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

/// A fitted ridge model: standardized features internally, intercept unpenalized.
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
        let rhs = xs.transpose() * yc;
        let weights = gram
            .cholesky()
            .map(|c| c.solve(&rhs))
            .unwrap_or_else(|| DVector::zeros(d));
        Ridge {
            mean,
            scale,
            weights,
            intercept: y_mean,
        }
    }

    /// Predictions for the rows of `x`.
    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        let d = self.mean.len();
        x.chunks_exact(d)
            .map(|row| {
                self.intercept
                    + row
                        .iter()
                        .enumerate()
                        .map(|(j, v)| (v - self.mean[j]) / self.scale[j] * self.weights[j])
                        .sum::<f64>()
            })
            .collect()
    }

    /// Absolute standardized weights (feature importances for DCI-style analyses).
    pub fn importances(&self) -> Vec<f64> {
        self.weights.iter().map(|w| w.abs()).collect()
    }
}

/// R² of predictions.
pub fn r2(y: &[f64], pred: &[f64]) -> f64 {
    let m = y.iter().sum::<f64>() / y.len() as f64;
    let ss_tot: f64 = y.iter().map(|v| (v - m).powi(2)).sum();
    let ss_res: f64 = y.iter().zip(pred).map(|(a, b)| (a - b).powi(2)).sum();
    if ss_tot > 0.0 { 1.0 - ss_res / ss_tot } else { f64::NAN }
}

fn rows(x: &[f64], d: usize, idx: &[usize]) -> Vec<f64> {
    idx.iter()
        .flat_map(|&i| x[i * d..(i + 1) * d].iter().copied())
        .collect()
}

/// The penalties tried by the inner cross-validation.
pub const ALPHAS: [f64; 7] = [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0];

/// Pooled out-of-fold R² of a ridge probe from `x` (`n × d`) to `y`, with `k` outer folds
/// grouped by `groups` (episode ids) and the penalty chosen per outer fold by a grouped inner
/// cross-validation on its training side. Returns (R², the chosen alphas).
pub fn ridge_probe(x: &[f64], d: usize, y: &[f64], groups: &[u64], k: usize, seed: u64) -> (f64, Vec<f64>) {
    let n = y.len();
    let folds = grouped_folds(groups, k, seed);
    let mut pred = vec![0.0; n];
    let mut chosen = Vec::new();
    for f in 0..k {
        let train: Vec<usize> = (0..n).filter(|&i| folds[i] != f).collect();
        let test: Vec<usize> = (0..n).filter(|&i| folds[i] == f).collect();
        if test.is_empty() || train.is_empty() {
            continue;
        }
        let (xt, yt, gt) = (
            rows(x, d, &train),
            train.iter().map(|&i| y[i]).collect::<Vec<_>>(),
            train.iter().map(|&i| groups[i]).collect::<Vec<_>>(),
        );
        let alpha = best_alpha(&xt, d, &yt, &gt, k.clamp(2, 3), seed ^ (f as u64 + 1));
        chosen.push(alpha);
        let model = Ridge::fit(&xt, d, &yt, alpha);
        for (&i, p) in test.iter().zip(model.predict(&rows(x, d, &test))) {
            pred[i] = p;
        }
    }
    (r2(y, &pred), chosen)
}

/// The penalty with the best pooled grouped-CV R² on (x, y).
fn best_alpha(x: &[f64], d: usize, y: &[f64], groups: &[u64], k: usize, seed: u64) -> f64 {
    let n = y.len();
    let folds = grouped_folds(groups, k, seed);
    let mut best = (f64::NEG_INFINITY, ALPHAS[0]);
    for alpha in ALPHAS {
        let mut pred = vec![0.0; n];
        for f in 0..k {
            let train: Vec<usize> = (0..n).filter(|&i| folds[i] != f).collect();
            let test: Vec<usize> = (0..n).filter(|&i| folds[i] == f).collect();
            if test.is_empty() || train.is_empty() {
                continue;
            }
            let yt: Vec<f64> = train.iter().map(|&i| y[i]).collect();
            let m = Ridge::fit(&rows(x, d, &train), d, &yt, alpha);
            for (&i, p) in test.iter().zip(m.predict(&rows(x, d, &test))) {
                pred[i] = p;
            }
        }
        let score = r2(y, &pred);
        if score > best.0 {
            best = (score, alpha);
        }
    }
    best.1
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_distr::{Distribution, StandardNormal};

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
}
