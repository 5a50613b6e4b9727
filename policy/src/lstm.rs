//! A one-layer LSTM with the parameter names and shapes of candle-nn's (and PyTorch's):
//! `weight_ih_l0` `[4H, in]`, `weight_hh_l0` `[4H, H]`, `bias_ih_l0`, `bias_hh_l0` `[4H]`.
//!
//! Why not candle-nn's: the cell is one fused op with its own backward (`ops::lstm_cell`).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// LSTM weights.
#[derive(Debug, Clone)]
pub struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
}

impl Lstm {
    /// An LSTM from `in_dim` to `hidden` under `vb` (values are set by the model's seeded init).
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            w_ih: vb.get((4 * hidden, in_dim), "weight_ih_l0")?,
            w_hh: vb.get((4 * hidden, hidden), "weight_hh_l0")?,
            b_ih: vb.get(4 * hidden, "bias_ih_l0")?,
            b_hh: vb.get(4 * hidden, "bias_hh_l0")?,
        })
    }

    /// The input part of the gate pre-activations, biases included: `[.., in]` -> `[.., 4H]`.
    pub fn project_inputs(&self, x: &Tensor) -> Result<Tensor> {
        let layer = candle_nn::Linear::new(self.w_ih.clone(), Some((&self.b_ih + &self.b_hh)?));
        crate::ops::linear(&layer, x)
    }

    /// One step from the projected input `[B, 4H]` and the state (h, c) -> the new (h, c).
    pub fn step(&self, projected: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let pre = (projected + h.matmul(&self.w_hh.t()?)?)?;
        crate::ops::lstm_cell(&pre, c)
    }
}
