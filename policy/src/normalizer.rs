//! Running observation normalizer (Welford/Chan merge in f64), owned by the learner: updated
//! from raw observations between weights versions, frozen within one, shipped with the weights.

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// Per-dimension running mean and variance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObsNormalizer {
    /// Number of samples seen.
    pub count: f64,
    /// Running mean.
    pub mean: Vec<f64>,
    /// Running sum of squared deviations.
    pub m2: Vec<f64>,
}

/// Added to the standard deviation (rsl_rl's `EmpiricalNormalization` uses 1e-2).
pub const STD_EPS: f64 = 1e-2;

impl ObsNormalizer {
    /// An empty normalizer (identity until it has seen data).
    pub fn new(dim: usize) -> Self {
        Self {
            count: 0.0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Merges a batch of raw observations (`rows * dim`, row-major).
    pub fn update(&mut self, batch: &[f32]) {
        let d = self.dim();
        let n = (batch.len() / d) as f64;
        if n == 0.0 {
            return;
        }
        let mut b_mean = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            for (m, &x) in b_mean.iter_mut().zip(row) {
                *m += x as f64;
            }
        }
        b_mean.iter_mut().for_each(|m| *m /= n);
        let mut b_m2 = vec![0.0f64; d];
        for row in batch.chunks_exact(d) {
            for ((s, &x), m) in b_m2.iter_mut().zip(row).zip(&b_mean) {
                *s += (x as f64 - m).powi(2);
            }
        }
        let total = self.count + n;
        for i in 0..d {
            let delta = b_mean[i] - self.mean[i];
            self.mean[i] += delta * n / total;
            self.m2[i] += b_m2[i] + delta * delta * self.count * n / total;
        }
        self.count = total;
    }

    /// Population variance per dimension (1 before any data).
    pub fn variance(&self) -> Vec<f64> {
        if self.count < 2.0 {
            vec![1.0; self.dim()]
        } else {
            self.m2.iter().map(|s| s / self.count).collect()
        }
    }

    /// `(x - mean) / (std + eps)` applied to a `[rows, dim]` tensor.
    pub fn normalize(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (mean, scale) = self.affine(x.device())?;
        x.broadcast_sub(&mean)?.broadcast_mul(&scale)
    }

    /// Mean and inverse scale as `[dim]` tensors.
    pub fn affine(&self, device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
        let mean: Vec<f32> = self.mean.iter().map(|&m| m as f32).collect();
        let scale: Vec<f32> = self
            .variance()
            .iter()
            .map(|&v| (1.0 / (v.sqrt() + STD_EPS)) as f32)
            .collect();
        Ok((
            Tensor::from_vec(mean, self.dim(), device)?,
            Tensor::from_vec(scale, self.dim(), device)?,
        ))
    }

    /// Normalizes a raw slice in place (the same arithmetic as `normalize`, for act time).
    pub fn normalize_slice(&self, x: &mut [f32]) {
        let var = self.variance();
        let d = self.dim();
        for row in x.chunks_exact_mut(d) {
            for i in 0..d {
                row[i] = ((row[i] as f64 - self.mean[i]) / (var[i].sqrt() + STD_EPS)) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merged_batches_match_a_two_pass_mean_and_variance() {
        let data: Vec<f32> = (0..300).map(|i| ((i * 37 % 101) as f32) * 0.1 - 3.0).collect();
        let mut norm = ObsNormalizer::new(3);
        for chunk in data.chunks(3 * 7) {
            norm.update(chunk);
        }
        for dim in 0..3 {
            let col: Vec<f64> = data.iter().skip(dim).step_by(3).map(|&x| x as f64).collect();
            let mean = col.iter().sum::<f64>() / col.len() as f64;
            let var = col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / col.len() as f64;
            assert!((norm.mean[dim] - mean).abs() < 1e-9);
            assert!((norm.variance()[dim] - var).abs() < 1e-9);
        }
    }
}
