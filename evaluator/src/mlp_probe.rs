//! A small nonlinear probe: an MLP (hidden 64 and 32, ReLU, as the study's `MLPRegressor(64, 32)`)
//! trained by Adam on standardized inputs and targets, scored like the ridge probe by pooled
//! out-of-fold R² with K folds **grouped by episode**. One network predicts every target at
//! once (one fit per fold instead of one per target and fold); R² is reported per target.
//!
//! Training stops early, as sklearn's `early_stopping=True`: a share of the training side's
//! *episodes* (never single samples of an episode that also trains) is held out, and training
//! stops when their loss has not improved for `patience` epochs; the best epoch's weights are
//! kept. Without it the probe overfits the few hundred episodes of a suite and scores below zero.
//!
//! Pure Rust on `f32` slices, deterministic for a seed (initialization and minibatch order).

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::probe::{grouped_folds, r2};

/// Training settings.
#[derive(Debug, Clone, Copy)]
pub struct MlpProbeConfig {
    /// Hidden widths.
    pub hidden: [usize; 2],
    /// Most passes over the training samples.
    pub max_epochs: usize,
    /// Stop after this many epochs without a lower validation loss (0: no early stopping, train
    /// for `max_epochs` on the whole training side).
    pub patience: usize,
    /// One in this many of the training side's episodes is held out for the validation loss.
    pub validation_every: usize,
    /// Minibatch size.
    pub batch: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// L2 penalty on the weights (sklearn's `alpha`).
    pub l2: f32,
}

impl Default for MlpProbeConfig {
    fn default() -> Self {
        Self {
            hidden: [64, 32],
            max_epochs: 200,
            patience: 10,
            validation_every: 10,
            batch: 128,
            lr: 1e-3,
            l2: 1e-4,
        }
    }
}

/// A dense layer with its Adam moments.
#[derive(Clone)]
struct Dense {
    w: Vec<f32>,
    b: Vec<f32>,
    n_in: usize,
    n_out: usize,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Dense {
    fn new(n_in: usize, n_out: usize, rng: &mut ChaCha8Rng) -> Self {
        let bound = (6.0 / n_in as f32).sqrt();
        let n = n_in * n_out + n_out;
        Self {
            w: (0..n_in * n_out).map(|_| rng.random_range(-bound..bound)).collect(),
            b: vec![0.0; n_out],
            n_in,
            n_out,
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// `out[r, o] = b[o] + sum_i x[r, i] w[i, o]`.
    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(rows * self.n_out);
        for r in 0..rows {
            let mut acc = self.b.clone();
            for (i, &xi) in x[r * self.n_in..(r + 1) * self.n_in].iter().enumerate() {
                let w = &self.w[i * self.n_out..(i + 1) * self.n_out];
                acc.iter_mut().zip(w).for_each(|(a, &w)| *a += xi * w);
            }
            out.extend_from_slice(&acc);
        }
        out
    }

    /// Gradients for output gradient `g`; returns (input gradient, weight+bias gradient).
    fn backward(&self, x: &[f32], g: &[f32], rows: usize) -> (Vec<f32>, Vec<f32>) {
        let mut dx = vec![0.0f32; rows * self.n_in];
        let mut dp = vec![0.0f32; self.n_in * self.n_out + self.n_out];
        let (dw, db) = dp.split_at_mut(self.n_in * self.n_out);
        for r in 0..rows {
            let gr = &g[r * self.n_out..(r + 1) * self.n_out];
            db.iter_mut().zip(gr).for_each(|(d, &g)| *d += g);
            for i in 0..self.n_in {
                let xi = x[r * self.n_in + i];
                let w = &self.w[i * self.n_out..(i + 1) * self.n_out];
                let dwi = &mut dw[i * self.n_out..(i + 1) * self.n_out];
                let mut s = 0.0f32;
                for ((d, &w), &g) in dwi.iter_mut().zip(w).zip(gr) {
                    *d += xi * g;
                    s += w * g;
                }
                dx[r * self.n_in + i] = s;
            }
        }
        (dx, dp)
    }

    fn adam(&mut self, grad: &[f32], cfg: &MlpProbeConfig, t: i32) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let n_w = self.w.len();
        for (k, &g) in grad.iter().enumerate() {
            let p = if k < n_w { &mut self.w[k] } else { &mut self.b[k - n_w] };
            let g = if k < n_w { g + cfg.l2 * *p } else { g };
            self.m[k] = b1 * self.m[k] + (1.0 - b1) * g;
            self.v[k] = b2 * self.v[k] + (1.0 - b2) * g * g;
            *p -= cfg.lr * (self.m[k] / c1) / ((self.v[k] / c2).sqrt() + eps);
        }
    }
}

/// Column means and standard deviations (1 where a column is constant).
fn standardizer(x: &[f64], d: usize) -> (Vec<f64>, Vec<f64>) {
    let n = (x.len() / d.max(1)).max(1) as f64;
    let mean: Vec<f64> = (0..d).map(|j| x.iter().skip(j).step_by(d).sum::<f64>() / n).collect();
    let sd: Vec<f64> = (0..d)
        .map(|j| {
            let v = x.iter().skip(j).step_by(d).map(|v| (v - mean[j]).powi(2)).sum::<f64>() / n;
            if v > 1e-24 { v.sqrt() } else { 1.0 }
        })
        .collect();
    (mean, sd)
}

fn standardize(x: &[f64], d: usize, (mean, sd): &(Vec<f64>, Vec<f64>)) -> Vec<f32> {
    x.iter()
        .enumerate()
        .map(|(k, &v)| ((v - mean[k % d]) / sd[k % d]) as f32)
        .collect()
}

/// A fitted MLP from `d` inputs to `t` outputs.
#[derive(Clone)]
struct Mlp {
    layers: [Dense; 3],
}

impl Mlp {
    fn predict(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let relu = |v: Vec<f32>| v.into_iter().map(|x| x.max(0.0)).collect::<Vec<_>>();
        let h1 = relu(self.layers[0].forward(x, rows));
        let h2 = relu(self.layers[1].forward(&h1, rows));
        self.layers[2].forward(&h2, rows)
    }

    /// Mean over rows of half the squared error summed over outputs.
    fn loss(&self, x: &[f32], y: &[f32], t: usize) -> f64 {
        let rows = y.len() / t;
        let out = self.predict(x, rows);
        out.iter()
            .zip(y)
            .map(|(o, y)| 0.5 * f64::from(o - y).powi(2))
            .sum::<f64>()
            / rows.max(1) as f64
    }

    /// One Adam step on the minibatch `idx` of `x` (`n × d`) and `y` (`n × t`).
    fn train_step(
        &mut self,
        (x, y): (&[f32], &[f32]),
        (d, t): (usize, usize),
        idx: &[usize],
        cfg: &MlpProbeConfig,
        step: i32,
    ) {
        let rows = idx.len();
        let xb: Vec<f32> = idx
            .iter()
            .flat_map(|&i| x[i * d..(i + 1) * d].iter().copied())
            .collect();
        let a1 = self.layers[0].forward(&xb, rows);
        let z1: Vec<f32> = a1.iter().map(|v| v.max(0.0)).collect();
        let a2 = self.layers[1].forward(&z1, rows);
        let z2: Vec<f32> = a2.iter().map(|v| v.max(0.0)).collect();
        let out = self.layers[2].forward(&z2, rows);
        // d(mean over batch of 0.5 * squared error summed over outputs)
        let g3: Vec<f32> = out
            .iter()
            .enumerate()
            .map(|(k, &o)| (o - y[idx[k / t] * t + k % t]) / rows as f32)
            .collect();
        let relu_grad = |g: Vec<f32>, a: &[f32]| -> Vec<f32> {
            g.iter().zip(a).map(|(g, a)| if *a > 0.0 { *g } else { 0.0 }).collect()
        };
        let (dz2, p3) = self.layers[2].backward(&z2, &g3, rows);
        let (dz1, p2) = self.layers[1].backward(&z1, &relu_grad(dz2, &a2), rows);
        let (_, p1) = self.layers[0].backward(&xb, &relu_grad(dz1, &a1), rows);
        for (layer, grad) in self.layers.iter_mut().zip([p1, p2, p3]) {
            layer.adam(&grad, cfg, step);
        }
    }

    /// Trains on standardized `train = (x, y)` (`n × d`, `n × t`) with mean squared error; with
    /// validation rows, keeps the weights of the epoch with the lowest validation loss and stops
    /// `cfg.patience` epochs after it.
    fn fit(
        train: (&[f32], &[f32]),
        val: Option<(&[f32], &[f32])>,
        d: usize,
        t: usize,
        cfg: &MlpProbeConfig,
        seed: u64,
    ) -> Self {
        let (x, y) = train;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let [h1, h2] = cfg.hidden;
        let mut mlp = Mlp {
            layers: [
                Dense::new(d, h1, &mut rng),
                Dense::new(h1, h2, &mut rng),
                Dense::new(h2, t, &mut rng),
            ],
        };
        let n = y.len() / t;
        let mut order: Vec<usize> = (0..n).collect();
        let mut step = 0;
        let mut best: Option<(f64, Mlp)> = None;
        let mut since_best = 0;
        for _ in 0..cfg.max_epochs {
            order.shuffle(&mut rng);
            for idx in order.chunks(cfg.batch.max(1)) {
                step += 1;
                mlp.train_step((x, y), (d, t), idx, cfg, step);
            }
            let Some((xv, yv)) = val else { continue };
            let loss = mlp.loss(xv, yv, t);
            if best.as_ref().is_none_or(|(b, _)| loss < *b) {
                best = Some((loss, mlp.clone()));
                since_best = 0;
            } else {
                since_best += 1;
                if since_best >= cfg.patience {
                    break;
                }
            }
        }
        best.map_or(mlp, |(_, m)| m)
    }
}

/// A probe's samples: representation `x` (`n × d`), targets `y` (`n × t`), both row-major, and
/// each sample's episode id.
#[derive(Debug, Clone, Copy)]
pub struct Samples<'a> {
    /// Representation rows.
    pub x: &'a [f64],
    /// Representation width.
    pub d: usize,
    /// Target rows.
    pub y: &'a [f64],
    /// Number of targets.
    pub t: usize,
    /// Episode id per sample.
    pub groups: &'a [u64],
}

/// Fits on standardized training rows `(x, y)` whose episodes are `groups`: with early stopping,
/// one in `cfg.validation_every` of those episodes (whole) is held out for the validation loss.
fn fit_with_validation(
    (x, y): (&[f32], &[f32]),
    groups: &[u64],
    (d, t): (usize, usize),
    cfg: &MlpProbeConfig,
    seed: u64,
) -> Mlp {
    let episodes = {
        let mut g = groups.to_vec();
        g.sort_unstable();
        g.dedup();
        g.len()
    };
    if cfg.patience == 0 || episodes < 2 * cfg.validation_every.max(2) {
        return Mlp::fit((x, y), None, d, t, cfg, seed);
    }
    let split = grouped_folds(groups, cfg.validation_every, seed ^ 0x7661_6c69);
    let rows = |val: bool| -> (Vec<f32>, Vec<f32>) {
        let keep: Vec<usize> = (0..groups.len()).filter(|&i| (split[i] == 0) == val).collect();
        (
            keep.iter()
                .flat_map(|&i| x[i * d..(i + 1) * d].iter().copied())
                .collect(),
            keep.iter()
                .flat_map(|&i| y[i * t..(i + 1) * t].iter().copied())
                .collect(),
        )
    };
    let (fit_rows, val_rows) = (rows(false), rows(true));
    Mlp::fit(
        (&fit_rows.0, &fit_rows.1),
        Some((&val_rows.0, &val_rows.1)),
        d,
        t,
        cfg,
        seed,
    )
}

/// Pooled out-of-fold R² per target of an MLP probe, with `k` folds grouped by episode.
/// Standardization statistics come from each fold's training side only.
pub fn mlp_probe(samples: &Samples, k: usize, cfg: &MlpProbeConfig, seed: u64) -> Vec<f64> {
    let Samples { x, d, y, t, groups } = *samples;
    let n = groups.len();
    let folds = grouped_folds(groups, k, seed);
    let mut pred = vec![0.0f64; n * t];
    for f in 0..k {
        let train: Vec<usize> = (0..n).filter(|&i| folds[i] != f).collect();
        let test: Vec<usize> = (0..n).filter(|&i| folds[i] == f).collect();
        if train.is_empty() || test.is_empty() {
            continue;
        }
        let pick = |src: &[f64], w: usize, idx: &[usize]| -> Vec<f64> {
            idx.iter()
                .flat_map(|&i| src[i * w..(i + 1) * w].iter().copied())
                .collect()
        };
        let (xt, yt) = (pick(x, d, &train), pick(y, t, &train));
        let (sx, sy) = (standardizer(&xt, d), standardizer(&yt, t));
        let model = fit_with_validation(
            (&standardize(&xt, d, &sx), &standardize(&yt, t, &sy)),
            &train.iter().map(|&i| groups[i]).collect::<Vec<_>>(),
            (d, t),
            cfg,
            seed ^ (f as u64 + 1),
        );
        let out = model.predict(&standardize(&pick(x, d, &test), d, &sx), test.len());
        for (r, &i) in test.iter().enumerate() {
            for j in 0..t {
                pred[i * t + j] = out[r * t + j] as f64 * sy.1[j] + sy.0[j];
            }
        }
    }
    (0..t)
        .map(|j| {
            let col = |v: &[f64]| v.iter().skip(j).step_by(t).copied().collect::<Vec<_>>();
            r2(&col(y), &col(&pred))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::probe::ridge_probe;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn the_mlp_probe_finds_a_nonlinear_factor_the_ridge_probe_misses() {
        // y0 = x0^2 - 1 (no linear part: population ridge R² = 0; Var = 2, noise Var 0.1 gives a
        // population R² of 2 / 2.1 = 0.95); y1 is pure noise (R² = 0).
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (n, d) = (2000, 4);
        let x: Vec<f64> = (0..n * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut y = Vec::with_capacity(2 * n);
        for i in 0..n {
            let e: f64 = StandardNormal.sample(&mut rng);
            y.push(x[i * d].powi(2) - 1.0 + e * 0.1f64.sqrt());
            y.push(StandardNormal.sample(&mut rng));
        }
        let groups: Vec<u64> = (0..n).map(|i| (i / 10) as u64).collect();
        let samples = Samples {
            x: &x,
            d,
            y: &y,
            t: 2,
            groups: &groups,
        };
        let scores = mlp_probe(&samples, 5, &MlpProbeConfig::default(), 3);
        assert!(scores[0] > 0.85, "MLP R² on x0^2: {}", scores[0]);
        assert!(scores[1].abs() < 0.08, "MLP R² on noise: {}", scores[1]);
        let y0: Vec<f64> = y.iter().step_by(2).copied().collect();
        let (ridge, _) = ridge_probe(&x, d, &y0, &groups, 5, 3);
        assert!(ridge.abs() < 0.03, "ridge R² on x0^2: {ridge}");
        // Deterministic for a seed.
        assert_eq!(scores, mlp_probe(&samples, 5, &MlpProbeConfig::default(), 3));
    }

    #[test]
    fn early_stopping_on_held_out_episodes_keeps_the_probe_from_fitting_noise() {
        // Targets constant within an episode (like a factor) and independent of x: the true R²
        // is 0. Trained to the end, the probe memorizes the training episodes and scores well
        // below 0 out of fold (-0.45 here); stopped on held-out episodes it stays much closer
        // to 0 (-0.14; picking the best of many epochs on 16 validation episodes still fits
        // them a little).
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (episodes, per, d) = (200, 5, 8);
        let n = episodes * per;
        let x: Vec<f64> = (0..n * d).map(|_| StandardNormal.sample(&mut rng)).collect();
        let per_episode: Vec<f64> = (0..episodes).map(|_| StandardNormal.sample(&mut rng)).collect();
        let y: Vec<f64> = (0..n).map(|i| per_episode[i / per]).collect();
        let groups: Vec<u64> = (0..n).map(|i| (i / per) as u64).collect();
        let samples = Samples {
            x: &x,
            d,
            y: &y,
            t: 1,
            groups: &groups,
        };
        let stopped = mlp_probe(&samples, 5, &MlpProbeConfig::default(), 1)[0];
        let unstopped = MlpProbeConfig {
            patience: 0,
            ..Default::default()
        };
        let to_the_end = mlp_probe(&samples, 5, &unstopped, 1)[0];
        assert!(stopped > -0.2, "early-stopped R² on noise: {stopped}");
        assert!(
            to_the_end < stopped - 0.2,
            "R² trained to the end {to_the_end} vs stopped {stopped}"
        );
    }
}
