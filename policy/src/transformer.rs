//! The history encoder shared by the Transformer and DynaMITE policies: per-step observation
//! and action embeddings, sinusoidal positions, post-norm encoder layers with a key-padding
//! mask, and a masked mean pool.
//!
//! Token t is (o_t, a_{t-1}), so the newest token always carries the current observation.
//! Layer norm and softmax are the fused ops of `crate::ops`, which have backward passes:
//! candle-nn's fused versions have none and would silently stop the gradients.

use candle_core::{D, DType, Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};

use crate::mlp::MlpStack;
use crate::ops::linear;

/// Layer norm over the last dimension with learned gain and bias.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    gain: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// A layer norm of width `dim` under `vb`.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gain: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::ops::layer_norm(x, &self.gain, &self.bias, 1e-5)
    }
}

/// One post-norm transformer encoder layer.
#[derive(Debug, Clone)]
struct EncoderLayer {
    qkv: Linear,
    out: Linear,
    ln1: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    ln2: LayerNorm,
    n_heads: usize,
}

impl EncoderLayer {
    fn new(d: usize, n_heads: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: candle_nn::linear(d, 3 * d, vb.pp("qkv"))?,
            out: candle_nn::linear(d, d, vb.pp("out"))?,
            ln1: LayerNorm::new(d, vb.pp("ln1"))?,
            ff1: candle_nn::linear(d, ff, vb.pp("ff1"))?,
            ff2: candle_nn::linear(ff, d, vb.pp("ff2"))?,
            ln2: LayerNorm::new(d, vb.pp("ln2"))?,
            n_heads,
        })
    }

    /// `x` is `[B, L, d]`; `key_bias` is `[B, 1, 1, L]` (0 for valid keys, -1e9 for padding).
    fn forward(&self, x: &Tensor, key_bias: &Tensor) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let hd = d / self.n_heads;
        let qkv = linear(&self.qkv, x)?
            .reshape((b, l, 3, self.n_heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let (q, k, v) = (
            qkv.get(0)?.contiguous()?,
            qkv.get(1)?.contiguous()?,
            qkv.get(2)?.contiguous()?,
        );
        let scores = (q.matmul(&k.t()?)? / (hd as f64).sqrt())?.broadcast_add(key_bias)?;
        let attn = crate::ops::softmax_last_dim(&scores)?;
        let ctx = attn.matmul(&v)?.permute((0, 2, 1, 3))?.reshape((b, l, d))?;
        let x = self.ln1.forward(&(x + linear(&self.out, &ctx)?)?)?;
        let ff = linear(&self.ff2, &crate::ops::gelu(&linear(&self.ff1, &x)?)?)?;
        self.ln2.forward(&(x + ff)?)
    }
}

/// Sinusoidal position table `[len, d]` (position 0 is the oldest token).
pub fn positions(len: usize, d: usize, device: &candle_core::Device) -> Result<Tensor> {
    let mut table = vec![0.0f32; len * d];
    for pos in 0..len {
        for i in 0..d / 2 {
            let freq = 1.0 / 10000f32.powf(2.0 * i as f32 / d as f32);
            table[pos * d + 2 * i] = (pos as f32 * freq).sin();
            table[pos * d + 2 * i + 1] = (pos as f32 * freq).cos();
        }
    }
    Tensor::from_vec(table, (len, d), device)
}

/// Sizes of the history encoder.
#[derive(Debug, Clone, Copy)]
pub struct EncoderDims {
    /// Observation size.
    pub obs_dim: usize,
    /// Action size.
    pub act_dim: usize,
    /// History length L.
    pub history_len: usize,
    /// Model width.
    pub d_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub ff_dim: usize,
    /// Encoder layers.
    pub n_layers: usize,
}

/// Embeddings, positions, encoder layers and the masked mean pool.
#[derive(Debug, Clone)]
pub struct HistoryEncoder {
    obs_embed: MlpStack,
    act_embed: MlpStack,
    proj: Linear,
    layers: Vec<EncoderLayer>,
    pe: Tensor,
}

impl HistoryEncoder {
    /// Builds the encoder under `vb`.
    pub fn new(dims: EncoderDims, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            obs_embed: MlpStack::new(dims.obs_dim, &[64], 64, vb.pp("obs_embed"))?,
            act_embed: MlpStack::new(dims.act_dim, &[32], 32, vb.pp("act_embed"))?,
            proj: candle_nn::linear(96, dims.d_model, vb.pp("proj"))?,
            layers: (0..dims.n_layers)
                .map(|i| EncoderLayer::new(dims.d_model, dims.n_heads, dims.ff_dim, vb.pp(format!("layer{i}"))))
                .collect::<Result<_>>()?,
            pe: positions(dims.history_len, dims.d_model, vb.device())?,
        })
    }

    /// `obs` `[B, L, obs]` (normalized), `prev_act` `[B, L, act]`, `mask` `[B, L]` (1 = valid;
    /// the newest token, last in L, is always valid) -> pooled features `[B, d_model]`.
    pub fn forward(&self, obs: &Tensor, prev_act: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let tokens = Tensor::cat(
            &[self.obs_embed.forward(obs)?, self.act_embed.forward(prev_act)?],
            D::Minus1,
        )?;
        let mut x = linear(&self.proj, &tokens)?.broadcast_add(&self.pe)?;
        let (b, l) = mask.dims2()?;
        let key_bias = ((mask.to_dtype(DType::F32)? - 1.0)? * 1e9)?.reshape((b, 1, 1, l))?;
        for layer in &self.layers {
            x = layer.forward(&x, &key_bias)?;
        }
        let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?;
        let summed = x.broadcast_mul(&m)?.sum(1)?;
        summed.broadcast_div(&m.sum(1)?)
    }
}
