//! The MLP actor-critic: separate policy and value MLPs over the current (normalized)
//! observation, ELU activations (the study's `MLP` encoder: obs -> 256 -> 256 -> 128 -> out).

use candle_core::{Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

/// A stack of linear layers with ELU between them (none after the last).
#[derive(Debug, Clone)]
pub struct MlpStack {
    layers: Vec<Linear>,
}

impl MlpStack {
    /// Layers `in_dim -> hidden... -> out_dim` under `vb` (`vb.pp("0")`, `vb.pp("1")`, ...).
    pub fn new(in_dim: usize, hidden: &[usize], out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let dims: Vec<usize> = std::iter::once(in_dim)
            .chain(hidden.iter().copied())
            .chain([out_dim])
            .collect();
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| candle_nn::linear(w[0], w[1], vb.pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// The last layer (its weights get the small output gain at initialization).
    pub fn last(&self) -> &Linear {
        self.layers.last().expect("an MLP stack has at least one layer")
    }
}

impl Module for MlpStack {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            h = crate::ops::linear(layer, &h)?;
            if i + 1 < self.layers.len() {
                h = crate::ops::elu(&h)?;
            }
        }
        Ok(h)
    }
}
