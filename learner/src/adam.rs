//! Adam without weight decay, with moments that can be checkpointed (candle-nn's AdamW keeps
//! them private and decays every weight, log-std included).

use candle_core::{Result, Tensor, Var, backprop::GradStore};

/// Adam hyperparameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamParams {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam state over a fixed list of named variables. The moments live in plain vectors and one
/// step is one fused pass per variable (candle ops would allocate a temporary per term).
#[derive(Debug)]
pub struct Adam {
    vars: Vec<(String, Var)>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    /// Steps taken.
    pub step: u64,
    params: AdamParams,
}

fn flat(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl Adam {
    /// Fresh state (zero moments).
    pub fn new(vars: Vec<(String, Var)>, params: AdamParams) -> Result<Self> {
        let m: Vec<Vec<f32>> = vars.iter().map(|(_, v)| vec![0.0; v.elem_count()]).collect();
        Ok(Self {
            v: m.clone(),
            m,
            vars,
            step: 0,
            params,
        })
    }

    /// The variables, in order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// Global L2 norm of the gradients of all variables.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0.0f64;
        for (_, var) in &self.vars {
            if let Some(g) = grads.get(var) {
                sq += flat(g)?.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
            }
        }
        Ok(sq.sqrt())
    }

    /// One step with learning rate `lr`, gradients scaled by `grad_scale` (for norm clipping).
    pub fn step(&mut self, grads: &GradStore, lr: f64, grad_scale: f64) -> Result<()> {
        self.step += 1;
        let AdamParams { beta1, beta2, eps } = self.params;
        let bc1 = 1.0 - beta1.powi(self.step as i32);
        let bc2 = 1.0 - beta2.powi(self.step as i32);
        // 1 - beta in f64 first: 0.999 is not exact in f32, and 1 - 0.999f32 is off by 1e-5.
        let (b1, b2, eps, scale) = (beta1 as f32, beta2 as f32, eps as f32, grad_scale as f32);
        let (one_m_b1, one_m_b2) = ((1.0 - beta1) as f32, (1.0 - beta2) as f32);
        let (inv_bc1, inv_bc2, lr) = ((1.0 / bc1) as f32, (1.0 / bc2) as f32, lr as f32);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let g = flat(g)?;
            let mut w = flat(var.as_tensor())?;
            for (((w, g), m), v) in w.iter_mut().zip(&g).zip(&mut self.m[i]).zip(&mut self.v[i]) {
                let g = g * scale;
                *m = b1 * *m + one_m_b1 * g;
                *v = b2 * *v + one_m_b2 * g * g;
                *w -= lr * (*m * inv_bc1) / ((*v * inv_bc2).sqrt() + eps);
            }
            var.set(&Tensor::from_vec(w, var.shape(), var.device())?)?;
        }
        Ok(())
    }

    /// Moments as named tensors (`m.<name>`, `v.<name>`) for checkpoints.
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::new();
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let t = |data: &Vec<f32>| Tensor::from_vec(data.clone(), var.shape(), var.device());
            out.push((format!("m.{name}"), t(&self.m[i])?));
            out.push((format!("v.{name}"), t(&self.v[i])?));
        }
        Ok(out)
    }

    /// Restores moments saved by `state_tensors`.
    pub fn load_state(&mut self, tensors: &std::collections::HashMap<String, Tensor>, step: u64) -> Result<()> {
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let get = |k: String| {
                tensors
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| candle_core::Error::Msg(format!("optimizer state lacks `{k}`")))
            };
            let (m, v) = (get(format!("m.{name}"))?, get(format!("v.{name}"))?);
            if m.dims() != var.dims() || v.dims() != var.dims() {
                return Err(candle_core::Error::Msg(format!(
                    "optimizer state for `{name}` has the wrong shape"
                )));
            }
            self.m[i] = flat(&m)?;
            self.v[i] = flat(&v)?;
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn first_adam_step_moves_each_weight_by_lr_against_the_gradient_sign() -> Result<()> {
        // With bias correction, step 1 is lr * g / (|g| + eps') = lr * sign(g).
        let w = Var::new(&[1.0f32, -2.0], &Device::Cpu)?;
        let mut adam = Adam::new(vec![("w".into(), w.clone())], AdamParams::default())?;
        let loss = (w.as_tensor().sqr()?.sum_all()? * 0.5)?; // grad = w
        adam.step(&loss.backward()?, 0.1, 1.0)?;
        let got = w.as_tensor().to_vec1::<f32>()?;
        assert!((got[0] - 0.9).abs() < 1e-6 && (got[1] + 1.9).abs() < 1e-6, "{got:?}");
        Ok(())
    }

    #[test]
    fn second_adam_step_matches_a_hand_computation() -> Result<()> {
        // Step 2 at w = 0.9, g = 0.9: m = 0.18, v = 0.001809, m_hat = 0.18 / 0.19,
        // v_hat = 0.001809 / 0.001999, w = 0.9 - 0.1 * m_hat / sqrt(v_hat) = 0.800412.
        let w = Var::new(&[1.0f32], &Device::Cpu)?;
        let mut adam = Adam::new(vec![("w".into(), w.clone())], AdamParams::default())?;
        for _ in 0..2 {
            let loss = (w.as_tensor().sqr()?.sum_all()? * 0.5)?;
            adam.step(&loss.backward()?, 0.1, 1.0)?;
        }
        let want = 0.9 - 0.1 * (0.18f64 / 0.19) / (0.001809f64 / 0.001999).sqrt();
        let got = w.as_tensor().to_vec1::<f32>()?[0] as f64;
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        let state = adam.state_tensors()?;
        assert!((state[0].1.to_vec1::<f32>()?[0] - 0.18).abs() < 1e-7, "first moment");
        Ok(())
    }
}
