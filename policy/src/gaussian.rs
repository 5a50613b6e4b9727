//! The diagonal Gaussian action distribution with a state-independent log-std.

use candle_core::{D, Result, Tensor};

const LOG_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

/// Log-probability of `actions` `[B, A]` under N(mean, exp(log_std)), summed over dims: `[B]`.
pub fn log_prob(mean: &Tensor, log_std: &Tensor, actions: &Tensor) -> Result<Tensor> {
    let z = actions.sub(mean)?.broadcast_div(&log_std.exp()?)?;
    let per_dim = (z.sqr()? * -0.5)?.broadcast_sub(log_std)?;
    let k = mean.dim(D::Minus1)? as f64;
    per_dim.sum(D::Minus1)? - k * LOG_SQRT_2PI
}

/// Entropy of the distribution (the same for every state): a scalar.
pub fn entropy(log_std: &Tensor) -> Result<Tensor> {
    let k = log_std.dim(D::Minus1)? as f64;
    log_std.sum_all()? + k * (0.5 + LOG_SQRT_2PI)
}

/// Analytic KL(old || new) per sample, `[B]`.
pub fn kl(old_mean: &Tensor, old_log_std: &Tensor, new_mean: &Tensor, new_log_std: &Tensor) -> Result<Tensor> {
    let old_var = (old_log_std * 2.0)?.exp()?;
    let new_var = (new_log_std * 2.0)?.exp()?;
    let diff2 = old_mean.sub(new_mean)?.sqr()?;
    let term = diff2.broadcast_add(&old_var)?.broadcast_div(&(new_var * 2.0)?)?;
    let log_ratio = new_log_std.broadcast_sub(old_log_std)?;
    (term.broadcast_add(&log_ratio)? - 0.5)?.sum(D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn log_prob_entropy_and_kl_match_closed_forms() -> Result<()> {
        let dev = Device::Cpu;
        let mean = Tensor::new(&[[0.0f32, 1.0]], &dev)?;
        let log_std = Tensor::new(&[0.0f32, (2.0f32).ln()], &dev)?;
        let a = Tensor::new(&[[1.0f32, 1.0]], &dev)?;
        // dim 0: N(0,1) at 1 -> -0.5 - ln sqrt(2 pi); dim 1: N(1, 2) at 1 -> -ln 2 - ln sqrt(2 pi)
        let expected = -0.5 - 2.0f64.ln() - 2.0 * LOG_SQRT_2PI;
        let lp = log_prob(&mean, &log_std, &a)?.to_vec1::<f32>()?[0] as f64;
        assert!((lp - expected).abs() < 1e-5, "{lp} vs {expected}");
        let h = entropy(&log_std)?.to_scalar::<f32>()? as f64;
        assert!((h - (1.0 + 2.0 * LOG_SQRT_2PI + 2.0f64.ln())).abs() < 1e-5);
        // KL(N(0,1) || N(1,2)) = ln 2 + (1 + 1)/(2*4) - 0.5 in one dimension.
        let m0 = Tensor::new(&[[0.0f32]], &dev)?;
        let m1 = Tensor::new(&[[1.0f32]], &dev)?;
        let s0 = Tensor::new(&[0.0f32], &dev)?;
        let s1 = Tensor::new(&[(2.0f32).ln()], &dev)?;
        let k = kl(&m0, &s0, &m1, &s1)?.to_vec1::<f32>()?[0] as f64;
        assert!((k - (2.0f64.ln() + 0.25 - 0.5)).abs() < 1e-5, "{k}");
        Ok(())
    }
}
