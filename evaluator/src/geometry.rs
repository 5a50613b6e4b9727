//! Geometry of a latent matrix `z` (`n × d`, row-major): the spectrum of its centered data —
//! the singular values σ of the centered `n × d` matrix and the eigenvalues λ of its covariance
//! (λ_i = σ_i² / (n − 1)) — and the dimension measures built on it: the entropy-based effective
//! rank of Roy & Vetterli (2007), the participation ratio, the condition number, and, kept
//! apart under its own name, the ratio (Σσ)² / Σσ² that the study this replaces called
//! "effective rank".
//!
//! Every spectrum has `d` entries in decreasing order (padded with zeros when n < d). A sample
//! with fewer than two rows or without any variance has no defined geometry: every measure is
//! NaN.

use nalgebra::{DMatrix, SymmetricEigen};

/// The centered data: `n × d`, each column minus its mean.
fn centered(z: &[f64], d: usize) -> DMatrix<f64> {
    assert!(d > 0, "geometry: zero columns");
    assert_eq!(z.len() % d, 0, "geometry: length {} is not a multiple of {d}", z.len());
    let n = z.len() / d;
    let mean: Vec<f64> = (0..d)
        .map(|j| z.iter().skip(j).step_by(d).sum::<f64>() / n.max(1) as f64)
        .collect();
    DMatrix::from_fn(n, d, |i, j| z[i * d + j] - mean[j])
}

/// `x` sorted decreasingly, negative rounding noise clamped to 0, padded with zeros to `d`.
fn descending(mut x: Vec<f64>, d: usize) -> Vec<f64> {
    x.iter_mut().for_each(|v| *v = v.max(0.0));
    x.resize(d, 0.0);
    x.sort_by(|a, b| b.total_cmp(a));
    x
}

/// Singular values of the centered data, decreasing, `d` of them.
fn singular_values(z: &[f64], d: usize) -> Vec<f64> {
    let x = centered(z, d);
    if x.nrows() < 2 {
        return vec![0.0; d];
    }
    descending(x.singular_values().iter().copied().collect(), d)
}

/// Eigenvalues of the covariance (denominator n − 1) of the centered data, decreasing, `d` of
/// them; computed by [`SymmetricEigen`].
fn covariance_eigenvalues(z: &[f64], d: usize) -> Vec<f64> {
    let x = centered(z, d);
    let n = x.nrows();
    if n < 2 {
        return vec![0.0; d];
    }
    let cov = (x.transpose() * &x) / (n as f64 - 1.0);
    descending(SymmetricEigen::new(cov).eigenvalues.iter().copied().collect(), d)
}

/// exp of the Shannon entropy (nats) of the distribution p_i = s_i / Σs; NaN if Σs = 0.
fn exp_entropy(s: &[f64]) -> f64 {
    crate::disentangle::entropy_of_weights(s)
        .map(f64::exp)
        .unwrap_or(f64::NAN)
}

/// (Σs)² / Σs²; NaN if all s are 0.
fn sum_ratio(s: &[f64]) -> f64 {
    let sum: f64 = s.iter().sum();
    let sq: f64 = s.iter().map(|x| x * x).sum();
    if sq > 0.0 { sum * sum / sq } else { f64::NAN }
}

/// σ_max / σ_min; infinite when σ_min is zero to working precision (below σ_max · max(n, d) ·
/// machine epsilon, the rank tolerance of LAPACK-style rank decisions); NaN if σ_max = 0.
fn condition(sigma: &[f64], n: usize) -> f64 {
    let (max, min) = (
        sigma.first().copied().unwrap_or(0.0),
        sigma.last().copied().unwrap_or(0.0),
    );
    if max.is_nan() || max <= 0.0 {
        f64::NAN
    } else if min <= max * n.max(sigma.len()) as f64 * f64::EPSILON {
        f64::INFINITY
    } else {
        max / min
    }
}

/// Entropy-based effective rank (Roy & Vetterli 2007) of `z` (`n × d`): exp(H(p)) with
/// p_i = σ_i / Σσ over the singular values of the centered data, H in nats. Between 1 and d.
pub fn effective_rank(z: &[f64], d: usize) -> f64 {
    exp_entropy(&singular_values(z, d))
}

/// (Σσ)² / Σσ² over the singular values of the centered data: **the quantity the study called
/// effective rank**. It is not Roy & Vetterli's effective rank ([`effective_rank`]), nor the
/// participation ratio ([`participation_ratio`], which is the same form over λ ∝ σ²); it lies
/// between 1 and d too but is a different number for any non-flat spectrum.
pub fn study_rank_ratio(z: &[f64], d: usize) -> f64 {
    sum_ratio(&singular_values(z, d))
}

/// Participation ratio (Σλ)² / Σλ² over the covariance eigenvalues of `z` (`n × d`).
pub fn participation_ratio(z: &[f64], d: usize) -> f64 {
    sum_ratio(&covariance_eigenvalues(z, d))
}

/// Condition number σ_max / σ_min of the centered data of `z` (`n × d`); `f64::INFINITY` when
/// σ_min is zero to working precision (σ_min ≤ σ_max · max(n, d) · ε, so always when n ≤ d).
pub fn condition_number(z: &[f64], d: usize) -> f64 {
    condition(&singular_values(z, d), z.len() / d.max(1))
}

/// The geometry of a latent matrix: its spectrum and the measures built on it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Geometry {
    /// Singular values σ of the centered data, decreasing (`d` of them).
    pub singular_values: Vec<f64>,
    /// Covariance eigenvalues λ (denominator n − 1), decreasing (`d` of them).
    pub eigenvalues: Vec<f64>,
    /// [`effective_rank`]: exp(H(σ / Σσ)).
    pub effective_rank: f64,
    /// [`study_rank_ratio`]: (Σσ)² / Σσ², what the study called effective rank.
    pub study_rank_ratio: f64,
    /// [`participation_ratio`]: (Σλ)² / Σλ².
    pub participation_ratio: f64,
    /// [`condition_number`]: σ_max / σ_min.
    pub condition_number: f64,
}

/// All of the geometry of `z` (`n × d`), each spectrum computed once.
///
/// # Panics
/// If `d` is 0 or `z.len()` is not a multiple of `d` (as every function here).
pub fn geometry(z: &[f64], d: usize) -> Geometry {
    let singular_values = singular_values(z, d);
    let eigenvalues = covariance_eigenvalues(z, d);
    Geometry {
        effective_rank: exp_entropy(&singular_values),
        study_rank_ratio: sum_ratio(&singular_values),
        participation_ratio: sum_ratio(&eigenvalues),
        condition_number: condition(&singular_values, z.len() / d),
        singular_values,
        eigenvalues,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn gaussian(len: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..len).map(|_| StandardNormal.sample(rng)).collect()
    }

    #[test]
    fn an_isotropic_gaussian_has_full_rank() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let (n, d) = (20_000, 8);
        let z: Vec<f64> = gaussian(n * d, &mut rng).iter().map(|x| 3.0 * x + 1.0).collect();
        let g = geometry(&z, d);
        assert!((g.effective_rank - 8.0).abs() < 0.1, "{g:?}");
        assert!((g.participation_ratio - 8.0).abs() < 0.2, "{g:?}");
        assert!((g.study_rank_ratio - 8.0).abs() < 0.1, "{g:?}");
        assert!(g.condition_number < 1.1, "{g:?}");
        // λ ≈ 9 (the variance), σ² = (n − 1) λ.
        for (s, l) in g.singular_values.iter().zip(&g.eigenvalues) {
            assert!((l - 9.0).abs() < 0.5, "{g:?}");
            assert!((s * s / (n as f64 - 1.0) - l).abs() < 1e-9 * l, "{g:?}");
        }
        assert_eq!(g.effective_rank, effective_rank(&z, d));
        assert_eq!(g.study_rank_ratio, study_rank_ratio(&z, d));
        assert_eq!(g.participation_ratio, participation_ratio(&z, d));
        assert_eq!(g.condition_number, condition_number(&z, d));
    }

    /// `n` points isotropic on a random 2-D subspace of R^8, plus `noise` · N(0, I).
    fn planar(n: usize, noise: f64, rng: &mut ChaCha8Rng) -> Vec<f64> {
        // Orthonormal basis of the plane: Gram–Schmidt on two Gaussian vectors.
        let a = gaussian(8, rng);
        let na = a.iter().map(|x| x * x).sum::<f64>().sqrt();
        let e1: Vec<f64> = a.iter().map(|x| x / na).collect();
        let b = gaussian(8, rng);
        let dot: f64 = b.iter().zip(&e1).map(|(x, y)| x * y).sum();
        let b: Vec<f64> = b.iter().zip(&e1).map(|(x, y)| x - dot * y).collect();
        let nb = b.iter().map(|x| x * x).sum::<f64>().sqrt();
        let e2: Vec<f64> = b.iter().map(|x| x / nb).collect();
        let mut z = Vec::with_capacity(n * 8);
        for _ in 0..n {
            let (s, t): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
            for j in 0..8 {
                let e: f64 = StandardNormal.sample(rng);
                z.push(s * e1[j] + t * e2[j] + noise * e);
            }
        }
        z
    }

    #[test]
    fn data_on_a_plane_has_rank_two() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        for noise in [0.0, 1e-9] {
            let g = geometry(&planar(20_000, noise, &mut rng), 8);
            assert!((g.effective_rank - 2.0).abs() < 0.05, "noise {noise}: {g:?}");
            assert!((g.participation_ratio - 2.0).abs() < 0.05, "noise {noise}: {g:?}");
            if noise == 0.0 {
                assert_eq!(g.condition_number, f64::INFINITY, "{g:?}");
            } else {
                assert!(g.condition_number > 1e8 && g.condition_number.is_finite(), "{g:?}");
            }
        }
    }

    #[test]
    fn a_hand_worked_spectrum() {
        // Columns 3·u1 and u2 with u1 = (1, 1, −1, −1)/2, u2 = (1, −1, 1, −1)/2 orthonormal and
        // centered, rotated by 30° and shifted: the centered data has singular values exactly 3
        // and 1.
        let u1 = [0.5, 0.5, -0.5, -0.5];
        let u2 = [0.5, -0.5, 0.5, -0.5];
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let z: Vec<f64> = (0..4)
            .flat_map(|i| {
                let (a, b) = (3.0 * u1[i], u2[i]);
                [a * c - b * s + 5.0, a * s + b * c - 2.0]
            })
            .collect();
        let g = geometry(&z, 2);
        assert!((g.singular_values[0] - 3.0).abs() < 1e-12 && (g.singular_values[1] - 1.0).abs() < 1e-12);
        assert!((g.eigenvalues[0] - 3.0).abs() < 1e-12 && (g.eigenvalues[1] - 1.0 / 3.0).abs() < 1e-12);
        assert!((g.study_rank_ratio - 1.6).abs() < 1e-9, "{g:?}");
        assert!((g.participation_ratio - 100.0 / 82.0).abs() < 1e-9, "{g:?}");
        let h = -(0.75f64 * 0.75f64.ln() + 0.25 * 0.25f64.ln());
        assert!((g.effective_rank - h.exp()).abs() < 1e-9, "{g:?}");
        assert!((g.condition_number - 3.0).abs() < 1e-9, "{g:?}");
    }

    #[test]
    fn degenerate_samples_have_no_geometry() {
        let g = geometry(&[1.0, 2.0, 1.0, 2.0, 1.0, 2.0], 2);
        assert!(g.effective_rank.is_nan() && g.participation_ratio.is_nan() && g.condition_number.is_nan());
        let g = geometry(&[1.0, 2.0], 2);
        assert!(g.study_rank_ratio.is_nan(), "{g:?}");
        // Fewer samples than dimensions: rank-deficient, so infinitely ill-conditioned.
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let g = geometry(&gaussian(3 * 5, &mut rng), 5);
        assert_eq!(g.singular_values.len(), 5);
        assert_eq!(g.condition_number, f64::INFINITY, "{g:?}");
    }
}
