//! Mutual information between continuous variables by the Kraskov–Stögbauer–Grassberger
//! estimator (algorithm 1, max-norm, `k` neighbours; default 5):
//! I(X; Y) = ψ(k) + ψ(N) − ⟨ψ(n_x + 1) + ψ(n_y + 1)⟩, in nats. Brute-force neighbour search,
//! O(N²): meant for the few thousand latent samples an evaluation collects.

/// The digamma function ψ(x) for x > 0 (recurrence to x ≥ 10, then the asymptotic series).
pub fn digamma(mut x: f64) -> f64 {
    let mut r = 0.0;
    while x < 10.0 {
        r -= 1.0 / x;
        x += 1.0;
    }
    let f = 1.0 / (x * x);
    r + x.ln() - 0.5 / x - f * (1.0 / 12.0 - f * (1.0 / 120.0 - f * (1.0 / 252.0 - f * (1.0 / 240.0 - f / 132.0))))
}

fn max_norm(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// Each column scaled to unit standard deviation (the max-norm neighbourhoods of KSG are not
/// scale invariant; constant columns are left as they are).
fn standardized(v: &[f64], d: usize) -> Vec<f64> {
    let n = v.len() / d;
    let mut out = v.to_vec();
    for j in 0..d {
        let m = (0..n).map(|i| v[i * d + j]).sum::<f64>() / n as f64;
        let sd = ((0..n).map(|i| (v[i * d + j] - m).powi(2)).sum::<f64>() / n as f64).sqrt();
        if sd > 0.0 {
            for i in 0..n {
                out[i * d + j] = (v[i * d + j] - m) / sd;
            }
        }
    }
    out
}

/// KSG estimate of I(X; Y) in nats for `n` samples: `x` is `n × dx`, `y` is `n × dy`
/// (row-major); every column is first scaled to unit standard deviation. Returns `None` if
/// there are not more than `k` samples.
pub fn ksg(x: &[f64], dx: usize, y: &[f64], dy: usize, k: usize) -> Option<f64> {
    let n = x.len() / dx;
    if n <= k || y.len() / dy != n || k == 0 {
        return None;
    }
    let (x, y) = (standardized(x, dx), standardized(y, dy));
    let xi = |i: usize| &x[i * dx..(i + 1) * dx];
    let yi = |i: usize| &y[i * dy..(i + 1) * dy];
    let mut acc = 0.0;
    let mut joint = vec![0.0f64; n];
    for i in 0..n {
        for (j, d) in joint.iter_mut().enumerate() {
            *d = if i == j {
                f64::INFINITY
            } else {
                max_norm(xi(i), xi(j)).max(max_norm(yi(i), yi(j)))
            };
        }
        let mut sorted = joint.clone();
        sorted.select_nth_unstable_by(k - 1, f64::total_cmp);
        let eps = sorted[k - 1];
        let (mut nx, mut ny) = (0usize, 0usize);
        for j in 0..n {
            if j != i {
                nx += usize::from(max_norm(xi(i), xi(j)) < eps);
                ny += usize::from(max_norm(yi(i), yi(j)) < eps);
            }
        }
        acc += digamma(nx as f64 + 1.0) + digamma(ny as f64 + 1.0);
    }
    Some(digamma(k as f64) + digamma(n as f64) - acc / n as f64)
}

/// Per-dimension MI: I(code_j; factor) for each column j of the `n × d` code.
pub fn per_dimension(code: &[f64], d: usize, factor: &[f64], k: usize) -> Vec<Option<f64>> {
    let n = code.len() / d;
    (0..d)
        .map(|j| {
            let col: Vec<f64> = (0..n).map(|i| code[i * d + j]).collect();
            ksg(&col, 1, factor, 1, k)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn digamma_known_values() {
        // ψ(1) = −γ, ψ(1/2) = −γ − 2 ln 2, ψ(10) from its series.
        let gamma = 0.577_215_664_901_532_9;
        assert!((digamma(1.0) + gamma).abs() < 1e-12);
        assert!((digamma(0.5) + gamma + 2.0 * 2f64.ln()).abs() < 1e-12);
        assert!((digamma(10.0) - 2.251_752_589_066_721).abs() < 1e-12);
    }

    fn gaussian_pair(rho: f64, n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut x = Vec::with_capacity(n);
        let mut y = Vec::with_capacity(n);
        for _ in 0..n {
            let a: f64 = StandardNormal.sample(&mut rng);
            let b: f64 = StandardNormal.sample(&mut rng);
            x.push(a);
            y.push(rho * a + (1.0 - rho * rho).sqrt() * b);
        }
        (x, y)
    }

    #[test]
    fn ksg_on_bivariate_gaussians_matches_the_closed_form() {
        // The estimator's spread at N = 1000 is a few hundredths of a nat: average 4 draws.
        for rho in [0.0, 0.5, 0.9] {
            let truth = -0.5 * (1.0f64 - rho * rho).ln();
            let est = (0..4)
                .map(|seed| {
                    let (x, y) = gaussian_pair(rho, 1000, seed);
                    ksg(&x, 1, &y, 1, 5).expect("enough samples")
                })
                .sum::<f64>()
                / 4.0;
            assert!((est - truth).abs() < 0.03, "rho {rho}: {est} vs {truth}");
        }
    }
}
